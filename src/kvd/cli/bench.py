"""``kvd bench``: run the bench emulators, check a bench, calibrate eps and mm per px."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``keygen``, ``emulate``, ``check`` and ``calibrate`` to the ``kvd bench`` group."""
    keygen = subparsers.add_parser(
        "keygen",
        help="make the bench's KVDC2 console key (256 random bits, file mode 0600)",
        description="Write a new pre-shared console key for KVDC2. Give the same file to the "
        "console and to kvd (console.key_file in bench.yaml); keep it readable by its owner only.",
    )
    keygen.add_argument("--out", type=Path, required=True, help="key file to write")
    keygen.add_argument("--force", action="store_true", help="replace an existing key file")
    keygen.set_defaults(func=_keygen)

    emulate = subparsers.add_parser(
        "emulate", help="run the robot (pty) and console (TCP, KVDC2) emulators"
    )
    emulate.add_argument("--time-scale", type=float, default=1.0, help="wall time per motor time")
    emulate.add_argument(
        "--sim", action="store_true", help="back the emulators with kvd.sim.SimPlatform"
    )
    emulate.add_argument(
        "--write-config", type=Path, help="write a bench.yaml pointing at the emulators"
    )
    emulate.add_argument(
        "--duration-s", type=float, default=None, help="stop after this long (default: Ctrl-C)"
    )
    emulate.add_argument(
        "--host", default="127.0.0.1", help="console address to bind (default: 127.0.0.1 only)"
    )
    emulate.add_argument("--port", type=int, default=0, help="console port (default: any free)")
    emulate.add_argument(
        "--key-file",
        type=Path,
        help="the console's KVDC2 key (default: <config>.key beside --write-config, made if "
        "missing, else a new one in a private temporary folder)",
    )
    emulate.add_argument(
        "--robot-protocol", choices=("KVD2", "KVD1"), default="KVD2", help="serial frame version"
    )
    emulate.add_argument(
        "--insecure-kvdc1",
        action="store_true",
        help="console speaks the unauthenticated KVDC1 (a warning on every connect)",
    )
    emulate.set_defaults(func=_emulate)

    check = subparsers.add_parser("check", help="connect, query status, make a small move, report")
    check.add_argument("--config", type=Path, required=True)
    check.add_argument(
        "--move-mm", type=float, default=1.0, help="size of the test push (and pull back)"
    )
    check.add_argument(
        "--turn-deg", type=float, default=10.0, help="size of the test turn (and back)"
    )
    check.set_defaults(func=_check)

    calibrate = subparsers.add_parser(
        "calibrate", help="measure eps (push-pull) or mm per px (camera)"
    )
    calibrate.add_argument("what", choices=("eps", "scale"))
    calibrate.add_argument("--config", type=Path, required=True)
    calibrate.add_argument(
        "--command-mm", type=float, default=10.0, help="eps: distance to command"
    )
    calibrate.add_argument(
        "--measured-mm", type=float, help="eps: measured distance (else prompted)"
    )
    calibrate.add_argument("--image", type=Path, help="scale: image file (else one camera frame)")
    calibrate.add_argument("--points", type=str, help="scale: 'u0,v0,u1,v1' of two marks in px")
    calibrate.add_argument("--known-mm", type=float, help="scale: distance between the two marks")
    calibrate.add_argument("--checkerboard", type=str, help="scale: inner corners 'COLSxROWS'")
    calibrate.add_argument("--square-mm", type=float, help="scale: checkerboard square size")
    calibrate.add_argument("--circle-mm", type=float, help="scale: diameter of a disc marker")
    calibrate.add_argument(
        "--write", action="store_true", help="save the result into the config file"
    )
    calibrate.set_defaults(func=_calibrate)

    rec = subparsers.add_parser(
        "record",
        help="save camera frames (lossless PNG + manifest) for labelling and fine-tuning",
        description="Save frames of the bench camera while the wire is moved (by hand, by "
        "`kvd console` or by the robot) as frame_NNNNNN.png with manifest.json / .jsonl (time "
        "of each frame, camera settings and exposure as the backend reports them, calibration). "
        "--emulate records the simulated camera of an emulated bench instead, moving the wire "
        "at random between frames. Ctrl-C stops and keeps everything recorded.",
    )
    rec.add_argument("--config", type=Path, default=None, help="bench.yaml (its camera section)")
    rec.add_argument("--out", type=Path, required=True, help="recording folder")
    stop = rec.add_mutually_exclusive_group(required=True)
    stop.add_argument("--frames", type=int, default=None, help="stop after this many frames")
    stop.add_argument("--duration-s", type=float, default=None, help="stop after this long")
    rec.add_argument("--every-s", type=float, default=0.0, help="at most one frame per S seconds")
    rec.add_argument("--emulate", action="store_true", help="the simulated camera instead")
    rec.add_argument("--phantom", default="arch-I", help="emulate: arch-I ... or random:SEED")
    rec.add_argument(
        "--appearance",
        choices=("nominal", "training", "foreign"),
        default="nominal",
        help="emulate: the sim camera's look (foreign: the held-out style)",
    )
    rec.add_argument("--seed", type=int, default=0, help="emulate: seed of the wire moves")
    rec.set_defaults(func=_record)


def _keygen(args: argparse.Namespace) -> int:
    from kvd.hardware.auth import generate_key_file

    try:
        path = generate_key_file(args.out, overwrite=args.force)
    except FileExistsError:
        print(f"kvd bench keygen: {args.out} exists (--force replaces it)", file=sys.stderr)
        return 2
    print(f"wrote {path} (256-bit key, mode 0600): set console.key_file: {path} in bench.yaml")
    return 0


def _emulator_key(args: argparse.Namespace) -> Path | None:
    """The key file the console emulator uses: --key-file, or a new one."""
    import tempfile

    from kvd.hardware.auth import generate_key_file

    if args.insecure_kvdc1:
        return None
    if args.key_file is not None:
        return args.key_file
    if args.write_config:
        path = args.write_config.with_suffix(".key")
        if path.exists():
            return path  # reused, never overwritten: it may be a real bench's key
    else:  # mkdtemp makes the folder 0700
        path = Path(tempfile.mkdtemp(prefix="kvd-emulator-")) / "console.key"
    return generate_key_file(path)


def _emulate(args: argparse.Namespace) -> int:
    from kvd.hardware.camera import BenchCameraConfig
    from kvd.hardware.config import BenchConfig, CalibrationConfig, save_bench_config
    from kvd.hardware.console import ConsoleConfig
    from kvd.hardware.emulators import ConsoleEmulator, KinematicWire, RobotEmulator, SimWire
    from kvd.hardware.errors import KeyFileError
    from kvd.hardware.robot import RobotConfig

    robot_wire = SimWire.default() if args.sim else KinematicWire()
    console_wire = SimWire.default() if args.sim else KinematicWire()
    try:
        key_file = _emulator_key(args)
        console_emulator = ConsoleEmulator(
            console_wire,
            key_file=key_file,
            insecure_kvdc1=args.insecure_kvdc1,
            time_scale=args.time_scale,
            host=args.host,
            port=args.port,
        )
    except KeyFileError as exc:
        print(f"kvd bench emulate: {exc}", file=sys.stderr)
        return 2
    robot_emulator = RobotEmulator(
        robot_wire, time_scale=args.time_scale, protocol=args.robot_protocol
    )
    with robot_emulator as robot, console_emulator as console:
        print(f"robot tty: {robot.port} ({robot.protocol})")
        print(f"console tcp: {console.host}:{console.port} ({console.protocol})")
        if key_file is not None:
            print(f"console key: {key_file}")
        else:
            print("WARNING: the console speaks KVDC1: unauthenticated", file=sys.stderr)
        if args.write_config:
            cal = robot_wire.calibration
            config = BenchConfig(
                robot=RobotConfig(port=robot.port, protocol=robot.protocol),
                camera=BenchCameraConfig(kind="none"),
                console=ConsoleConfig(
                    host=console.host,
                    port=console.port,
                    key_file=None if key_file is None else str(key_file.resolve()),
                    insecure_kvdc1=args.insecure_kvdc1,
                ),
                calibration=CalibrationConfig(
                    cal.mm_per_px, cal.origin_mm, cal.width_px, cal.height_px
                ),
            )
            print(f"wrote {save_bench_config(config, args.write_config)}")
        print("emulating; Ctrl-C to stop", flush=True)
        end = None if args.duration_s is None else time.monotonic() + args.duration_s
        try:
            while end is None or time.monotonic() < end:
                time.sleep(0.1)
        except KeyboardInterrupt:
            pass
    print("emulators stopped")
    return 0


def _check(args: argparse.Namespace) -> int:
    from kvd.hardware.config import load_bench_config
    from kvd.hardware.errors import HardwareError
    from kvd.hardware.platform import BenchPlatform

    try:
        config = load_bench_config(args.config)
    except (ValueError, FileNotFoundError) as exc:
        print(f"kvd bench check: {exc}", file=sys.stderr)
        return 2
    where = (
        config.robot.port
        if config.driver == "robot"
        else f"{config.console.host}:{config.console.port}"
    )
    print(f"driver: {config.driver} at {where}")
    try:
        with BenchPlatform(config) as bench:
            status = bench.driver.status()
            print(
                f"status: {status.state}, position {status.position_mm:.3f} mm, "
                f"rotation {status.rotation_deg:.3f} deg, fault {status.fault_code}"
            )
            for t_mm, r_deg in ((args.move_mm, args.turn_deg), (-args.move_mm, -args.turn_deg)):
                t0 = time.monotonic()
                report = bench.move(t_mm, r_deg)
                print(
                    f"move {t_mm:+.3f} mm {r_deg:+.3f} deg: executed {report.translation_mm:+.3f} mm "
                    f"{report.rotation_deg:+.3f} deg, T_P {report.push_time_ms:.1f} ms, "
                    f"T_R {report.rotate_time_ms:.1f} ms, wall {1000 * (time.monotonic() - t0):.0f} ms"
                    + (f", {report.message}" if report.message else "")
                )
            if bench.frame_source is not None:
                frame = bench.capture()
                print(
                    f"camera: frame {frame.shape[1]}x{frame.shape[0]} px, mean {frame.mean():.1f}"
                )
            else:
                print("camera: none configured")
    except HardwareError as exc:
        print(f"check failed: {type(exc).__name__}: {exc}")
        return 1
    print("check ok")
    return 0


def _calibrate(args: argparse.Namespace) -> int:
    import dataclasses

    from kvd.hardware.config import load_bench_config, save_bench_config

    config = load_bench_config(args.config)
    if args.what == "eps":
        from kvd.hardware.robot import SerialRobot

        if config.driver != "robot":
            print("eps calibration needs driver: robot")
            return 2

        def measure(report) -> float:
            if args.measured_mm is not None:
                return args.measured_mm
            return float(
                input(f"commanded {report.translation_mm:.3f} mm; measured distance in mm: ")
            )

        with SerialRobot(config.robot, config.limits) as robot:
            eps = robot.calibrate_wheel_correction(args.command_mm, measure)
        old = config.robot.motor.wheel_correction_mm
        print(f"wheel_correction_mm: {eps:.4f} (was {old:.4f})")
        motor = dataclasses.replace(config.robot.motor, wheel_correction_mm=eps)
        config = dataclasses.replace(config, robot=dataclasses.replace(config.robot, motor=motor))
    else:
        mm_per_px = _measure_scale(args, config)
        if mm_per_px is None:
            return 2
        print(f"mm_per_px: {mm_per_px:.6f} (was {config.calibration.mm_per_px:.6f})")
        config = dataclasses.replace(
            config, calibration=dataclasses.replace(config.calibration, mm_per_px=mm_per_px)
        )
    if args.write:
        print(f"wrote {save_bench_config(config, args.config)}")
    return 0


def _measure_scale(args: argparse.Namespace, config) -> float | None:
    import cv2

    from kvd.hardware import camera

    if args.image is not None:
        image = cv2.imread(str(args.image), cv2.IMREAD_UNCHANGED)
        if image is None:
            print(f"cannot read image {args.image}")
            return None
        image = camera.to_mono8(image)
    else:
        source = camera.open_frame_source(config.camera)
        if source is None:
            print("no --image and no camera configured")
            return None
        with source:
            image = source.read()
    if args.points and args.known_mm:
        u0, v0, u1, v1 = (float(v) for v in args.points.split(","))
        return camera.mm_per_px_from_points((u0, v0), (u1, v1), args.known_mm)
    if args.checkerboard and args.square_mm:
        cols, rows = (int(v) for v in args.checkerboard.lower().split("x"))
        mm_per_px, spread = camera.mm_per_px_from_checkerboard(image, (cols, rows), args.square_mm)
        print(f"checkerboard corner spacing spread: {100 * spread:.2f} %")
        return mm_per_px
    if args.circle_mm:
        return camera.mm_per_px_from_circle(image, args.circle_mm)
    print("scale needs --points with --known-mm, --checkerboard with --square-mm, or --circle-mm")
    return None


def _record(args: argparse.Namespace) -> int:
    import sys

    from kvd.hardware.errors import HardwareError
    from kvd.hardware.recording import RecordConfig, camera_settings_dict, record
    from kvd.perception.model_card import command_line

    try:
        rc = RecordConfig(frames=args.frames, duration_s=args.duration_s, every_s=args.every_s)
    except ValueError as exc:
        print(f"kvd bench record: {exc}", file=sys.stderr)
        return 2
    between = None
    if args.emulate:
        source, calibration, camera, between = _emulated_camera(args)
    else:
        from kvd.hardware.camera import open_frame_source
        from kvd.hardware.config import load_bench_config

        if args.config is None:
            print("kvd bench record: give --config bench.yaml (or --emulate)", file=sys.stderr)
            return 2
        try:
            config = load_bench_config(args.config)
        except (FileNotFoundError, ValueError) as exc:
            print(f"kvd bench record: {exc}", file=sys.stderr)
            return 2
        source = open_frame_source(config.camera)
        if source is None:
            print("kvd bench record: the config has no camera (camera.kind: none)", file=sys.stderr)
            return 2
        calibration = config.calibration.to_calibration()
        camera = camera_settings_dict(config.camera)
    try:
        with source:
            summary = record(
                source,
                args.out,
                rc,
                calibration=calibration,
                camera=camera,
                note=command_line(),
                between=between,
            )
    except HardwareError as exc:
        print(f"kvd bench record: camera: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 3
    print(
        f"recorded {summary.frames} frames in {summary.seconds:.1f} s ({summary.stopped}) to "
        f"{summary.folder}/ with manifest.json"
    )
    return 0 if summary.frames else 1


def _emulated_camera(args: argparse.Namespace):
    import numpy as np

    from kvd.cli.sim import load_phantom
    from kvd.hardware.emulators import SimFrameSource, SimWire
    from kvd.sim import SimPlatform, appearance_style

    look = None if args.appearance == "nominal" else appearance_style(args.appearance)
    plat = SimPlatform(load_phantom(args.phantom), appearance=look)
    plat.reset(seed=args.seed)
    rng = np.random.default_rng(args.seed)
    lim = plat.limits

    def move(_: int) -> None:  # a stand-in for the operator feeding the wire
        report = plat.move(
            float(rng.uniform(-0.3, 1.0) * lim.max_translation_mm),
            float(rng.uniform(-1.0, 1.0) * lim.max_rotation_deg),
        )
        if report.refused:
            plat.reset(seed=int(rng.integers(2**31)))

    camera = {"kind": "emulated", "phantom": plat.phantom.name, "appearance": args.appearance}
    return SimFrameSource(SimWire(plat)), plat.calibration, camera, move
