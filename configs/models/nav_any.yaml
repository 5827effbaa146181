# The recipe of the shipped policy src/kvd/assets/models/any/nav_any.pt: its training config
# (read from the file, schema 1 migrated), only what differs from the defaults.
# kvd train --config configs/models/nav_any.yaml --out runs/nav_any
# pool: default is the user's phantom pool ($KVD_PHANTOM_POOL or ~/.cache/kvd/phantoms).
schema_version: 2
env:
  phantoms:
    seeds:
    - 0
    - 600
    pool: default
    repeat: 4
  task:
    target: any
    success_region: point  # what it was trained with (the default for any-target runs is section)
    remaining: geodesic
  observation:
    variant: state
    state_features:
    - tip
    - tip_delta
    - to_path
    - path_dir
    - to_target
    - path_remaining
    - inserted
    - last_action
    - time
    - tip_heading
  randomization:
    tip_angle_deg:
    - 30.0
    - 60.0
    tip_length_mm:
    - 14.0
    - 26.0
    shaft_stiffness_scale:
    - 0.5
    - 2.0
    tip_stiffness_scale:
    - 0.5
    - 2.0
    friction_coefficient:
    - 0.04
    - 0.15
    start_depth_mm: 5.0
    start_tilt_deg: 3.0
    start_insertion_mm: 5.0
    appearance:
      brightness:
      - -0.08
      - 0.08
      contrast:
      - 0.8
      - 1.2
      noise_sigma:
      - 1.0
      - 7.0
      blur_sigma_mm:
      - 0.0
      - 0.2
      vignetting:
      - 0.1
      - 0.4
      shift_mm: 0.0
      scale:
      - 1.0
      - 1.0
      base:
        brightness: 0.0
        contrast: 1.0
        noise_sigma: 3.0
        blur_sigma_mm: 0.08
        vignetting: 0.25
        shift_mm:
        - 0.0
        - 0.0
        scale: 1.0
        background_level: 0.86
        silicone_level: 0.8
        lumen_level: 0.68
        wall_level: 0.93
        outline_level: 0.5
        wire_level: 0.16
        tip_level: 0.06
        light_gradient: 0.0
        light_angle_deg: 0.0
    camera_shift_mm: 2.0
    camera_scale: 0.02
    tip_noise_px:
    - 0.0
    - 3.0
    tip_dropout: 0.02
run:
  steps: 200000
  seed: 1
  eval_episodes: 30
