# Issue 32 experiment: the paper's `kvd` image variant (the explicit observation through the
# frozen CNN and its projection) as the DAgger student, otherwise configs/experiments/dagger-state-any-rich.yaml.
# kvd train --config configs/experiments/dagger-kvd-any.yaml --out runs/dagger_kvd
schema_version: 2
algorithm: dagger
env:
  phantoms:
    seeds:
    - 0
    - 600
    pool: null
  task:
    target: any
    remaining: geodesic
  observation:
    variant: kvd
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
  seed: 0
  eval_every: 1
  eval_episodes: 20
dagger:
  rounds: 4
  episodes: 60
  workers: 2
  epochs: 100
