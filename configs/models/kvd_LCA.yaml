# The recipe of the shipped policy src/kvd/assets/models/kvd/nav_LCA.pt: its training config
# (read from the file, schema 1 migrated), only what differs from the defaults.
# kvd train --config configs/models/kvd_LCA.yaml --out runs/kvd_LCA
schema_version: 2
env:
  task:
    target: LCA
  camera:
    binned_noise: true
run:
  steps: 120000
  eval_every: 5000
  eval_episodes: 20
