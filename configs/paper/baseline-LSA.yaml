# The paper's Table I: variant baseline to the LSA on the arch-I phantom (150000 steps, as in the
# paper's training of the LSA), success at the paper's target point (delta = 40 px).
# kvd train --config configs/paper/baseline-LSA.yaml --out runs/paper/baseline-LSA
schema_version: 2
env:
  task:
    target: LSA
  observation:
    variant: baseline
run:
  steps: 150000
