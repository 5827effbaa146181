# The paper's Table I: variant kvd to the LSA on the arch-I phantom (150000 steps, as in the
# paper's training of the LSA), success at the paper's target point (delta = 40 px).
# kvd train --config configs/paper/kvd-LSA.yaml --out runs/paper/kvd-LSA
schema_version: 2
env:
  task:
    target: LSA
  observation:
    variant: kvd
run:
  steps: 150000
