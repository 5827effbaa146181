# The paper's Table I: variant pc+eo to the LCA on the arch-I phantom (300000 steps, as in the
# paper's training of the LCA), success at the paper's target point (delta = 40 px).
# kvd train --config configs/paper/pc+eo-LCA.yaml --out runs/paper/pc+eo-LCA
schema_version: 2
env:
  task:
    target: LCA
  observation:
    variant: pc+eo
run:
  steps: 300000
