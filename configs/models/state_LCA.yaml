# The recipe of the shipped policy src/kvd/assets/models/nav_LCA.pt: its training config
# (read from the file, schema 1 migrated), only what differs from the defaults.
# kvd train --config configs/models/state_LCA.yaml --out runs/state_LCA
schema_version: 2
env:
  task:
    target: LCA
  observation:
    variant: state
sac:
  normalize_features: true
  feature_projection: 0
run:
  steps: 80000
  eval_every: 5000
  eval_episodes: 20
