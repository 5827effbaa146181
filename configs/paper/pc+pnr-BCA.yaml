# The paper's Table I: variant pc+pnr to the BCA on the arch-I phantom (300000 steps, as in the
# paper's training of the BCA), success at the paper's target point (delta = 40 px).
# kvd train --config configs/paper/pc+pnr-BCA.yaml --out runs/paper/pc+pnr-BCA
schema_version: 2
env:
  task:
    target: BCA
  observation:
    variant: pc+pnr
run:
  steps: 300000
