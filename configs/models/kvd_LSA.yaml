# The recipe of the shipped policy src/kvd/assets/models/kvd/nav_LSA.pt: its training config
# (read from the file, schema 1 migrated), only what differs from the defaults.
# kvd train --config configs/models/kvd_LSA.yaml --out runs/kvd_LSA
schema_version: 2
env:
  camera:
    binned_noise: true
run:
  steps: 55000
  eval_every: 5000
  eval_episodes: 20
