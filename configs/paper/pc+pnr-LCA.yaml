# The paper's Table I: variant pc+pnr to the LCA on the arch-I phantom (300000 steps, as in the
# paper's training of the LCA), success at the paper's target point (delta = 40 px).
# kvd train --config configs/paper/pc+pnr-LCA.yaml --out runs/paper/pc+pnr-LCA
schema_version: 2
env:
  task:
    target: LCA
  observation:
    variant: pc+pnr
run:
  steps: 300000
