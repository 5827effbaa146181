# The recipe of the shipped policy src/kvd/assets/models/nav_BCA.pt: its training config
# (read from the file, schema 1 migrated), only what differs from the defaults.
# kvd train --config configs/models/state_BCA.yaml --out runs/state_BCA
schema_version: 2
env:
  task:
    target: BCA
  observation:
    variant: state
run:
  steps: 60000
  eval_every: 5000
  eval_episodes: 20
