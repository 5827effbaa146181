# The recipe of the shipped policy src/kvd/assets/models/kvd/nav_BCA.pt: its training config
# (read from the file, schema 1 migrated), only what differs from the defaults.
# kvd train --config configs/models/kvd_BCA.yaml --out runs/kvd_BCA
schema_version: 2
env:
  task:
    target: BCA
  camera:
    binned_noise: true
run:
  steps: 120000
  eval_every: 5000
  eval_episodes: 20
