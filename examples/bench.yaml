# kvd bench configuration: `kvd bench check --config examples/bench.yaml`.
# Every key is validated; an unknown key or a value out of range is an error naming the key.
driver: robot            # robot (serial feeding robot) | console (master-slave console over TCP)

robot:
  port: /dev/ttyUSB0     # `kvd bench emulate` prints a pty path to use instead
  baud: 115200
  reply_timeout_ms: 200  # ACK / STAT / PONG
  done_margin_ms: 500    # allowed past the motor time T_P / T_R before a missing DONE is an error
  poll_interval_ms: 50   # STAT heartbeat while a motor runs
  watchdog_ms: 300       # no reply for this long during a motion: STOP and raise
  retries: 1             # resends of a garbled / lost reply before STOP and raise
  protocol: KVD2         # frame version: KVD2 (CRC-16) | KVD1 (CRC-8, older firmware)
  motor:                 # T_P = 60000 S / (2 pi rpm d (r + eps)), T_R = 60000 theta / (360 rpm d c)
    push_rpm: 1000.0
    rotate_rpm: 1000.0
    reduction_ratio: 0.02     # d
    wheel_radius_mm: 8.0      # r
    wheel_correction_mm: 0.2  # eps: `kvd bench calibrate eps`
    gear_ratio: 0.5           # c

console:
  host: 127.0.0.1
  port: 5555
  key_file: null         # KVDC2 key (`kvd bench keygen --out bench.key`, relative to this file); driver: console needs it
  insecure_kvdc1: false  # true: unauthenticated KVDC1 for a console that cannot do KVDC2 (warns on every connect)
  max_auth_failures: 3   # console replies failing authentication before the link is closed for good
  connect_timeout_s: 2.0
  reply_timeout_s: 2.0
  move_timeout_s: 30.0
  reconnect_attempts: 5
  backoff_initial_s: 0.1
  backoff_max_s: 5.0

camera:
  kind: opencv           # opencv (live) | replay (folder of frames or a video) | none
  device: 0              # OpenCV index or URL / GStreamer pipeline
  path: null             # replay: folder or video file
  loop: false
  width_px: 2448
  height_px: 2048
  exposure: null         # backend-specific units; null leaves the driver's setting
  gain: null
  frame_timeout_s: 1.0
  record_dir: null       # save every captured frame as PNG (replay it later with kind: replay)

limits:                  # the paper's S, R and movement range [-d_b, d_f]
  max_translation_mm: 20.0
  max_rotation_deg: 90.0
  forward_range_mm: 400.0
  backward_range_mm: 20.0

calibration:             # `kvd bench calibrate scale`
  mm_per_px: 0.1
  origin_mm: [0.0, 0.0]
  width_px: 2448
  height_px: 2048

log_path: null           # JSONL file of every command and reply (`kvd run` writes OUT/bench_log.jsonl)

# `kvd run --platform bench`: where the task lies in the camera frame (px of the calibrated
# width_px x height_px frame; pick them once on a frame of your phantom). The values below are
# those of the simulated arch-I phantom in the 2448x2048 sim camera: replace them with yours.
targets_px:              # the target point per branch; --target LSA|LCA|BCA needs its entry
  LSA: [1531.9, 351.1]
  LCA: [1236.4, 277.5]
  BCA: [968.6, 339.8]
start_tip_px: null       # [x, y] where the tip lies at the start; null: not checked
sheath_px: null          # [x, y] where the wire leaves the sheath; the tip detector ignores that end
start_tip_tolerance_px: 50.0  # kvd run refuses to move when the detected start tip is farther

# Perception weights for this bench (`kvd perception train-seg / train-tip --images DIR` fine-tune
# them on its own frames); null: the shipped ones. `--seg-weights` / `--tip-weights` override.
seg_weights: null
tip_weights: null
