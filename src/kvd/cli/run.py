"""``kvd run``: a trained policy on the sim or the (emulated) bench, by one option (Algorithm 1)."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import sys
from pathlib import Path
from typing import Any

import numpy as np

from kvd.config import EnvConfig
from kvd.constants import TARGETS

# Emulated firmware runs the sim's physics when a motion ends, before it sends DONE (tens to
# hundreds of ms on a loaded machine): give the host link more patience than a real robot needs.
_EMULATED_ROBOT_TIMEOUTS_MS = {"reply_timeout_ms": 2000.0, "done_margin_ms": 10_000.0}
_EMULATED_WATCHDOG_MS = 10_000.0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the top-level ``kvd run`` command."""
    p = subparsers.add_parser(
        "run",
        help="run a trained policy (test mode) on the sim or the bench: --platform sim|bench",
        description=(
            "Algorithm 1 in test mode: segment the vessels (FR-UNet), detect the tip (YOLOv8 + "
            "tracker), plan (BDA-star), then act step by step with the trained policy "
            "(deterministic). The same command runs on the simulator (--platform sim) or on "
            "the bench (--platform bench --config bench.yaml; --emulate runs the robot firmware "
            "and camera emulators backed by the simulator). The wire is retracted to the start "
            "at the end, also after an error or Ctrl-C. Writes trajectory.json, frames/ and "
            "run.mp4 (and the bench's command log) under --out."
        ),
    )
    p.add_argument("--platform", choices=("sim", "bench"), default="sim")
    p.add_argument(
        "--policy",
        required=True,
        type=Path,
        help="`kvd train` run folder, SB3 .zip, or exported .pt",
    )
    p.add_argument("--target", choices=TARGETS, default=None, help="default: the policy's")
    p.add_argument("--out", type=Path, default=Path("kvd_out/run"), help="output folder")
    p.add_argument("--config", type=Path, default=None, help="bench: bench.yaml")
    p.add_argument(
        "--emulate",
        action="store_true",
        help="bench: start the robot/console and camera emulators backed by the simulator",
    )
    p.add_argument(
        "--time-scale", type=float, default=1.0, help="emulate: wall time per motor time"
    )
    p.add_argument(
        "--phantom",
        default="arch-I",
        help="sim/emulate: arch-I, arch-II, arch-III, bovine, random:SEED",
    )
    p.add_argument("--width-px", type=int, default=2448, help="sim/emulate: camera width")
    p.add_argument("--height-px", type=int, default=2048, help="sim/emulate: camera height")
    p.add_argument(
        "--tip",
        choices=("yolo", "oracle"),
        default="yolo",
        help="oracle: sim ground truth (sim only)",
    )
    p.add_argument(
        "--segmenter",
        choices=("frunet", "oracle"),
        default="frunet",
        help="oracle: the sim's lumen mask (sim only)",
    )
    from kvd.perception.weights import add_weight_arguments

    add_weight_arguments(p)
    p.add_argument(
        "--max-steps", type=int, default=None, help="default: the policy's episode length"
    )
    p.add_argument(
        "--initial-rotation-deg",
        type=float,
        default=0.0,
        help="draw the start rotation in +-this (0: start as the wire lies)",
    )
    p.add_argument("--seed", type=int, default=0, help="episode seed")
    p.add_argument(
        "--show", action="store_true", help="live window (needs a display and GUI OpenCV)"
    )
    p.add_argument("--no-frames", action="store_true", help="write no frames/ and no MP4")
    p.add_argument("--video-width-px", type=int, default=612, help="width of frames and MP4")
    from kvd.cli.options import add_device_option

    add_device_option(p)
    p.set_defaults(func=_run)


class _SetupError(Exception):
    """A usage or configuration problem found before anything moved (exit code 2)."""


# ----------------------------------------------------------------------------- platforms


def _phantom(spec: str) -> Any:
    from kvd.cli.sim import load_phantom

    try:
        return load_phantom(spec)
    except (KeyError, ValueError) as exc:
        raise _SetupError(f"--phantom {spec!r}: {exc}") from exc


def _sim_platform(args: argparse.Namespace, env_cfg: EnvConfig) -> Any:
    """The sim bench at ``--width-px``, with the policy's env limits and camera noise model
    (``EnvConfig.camera.binned_noise``)."""
    from kvd.envs import sim_camera
    from kvd.sim import SimPlatform

    phantom = _phantom(args.phantom)
    print(f"sim: phantom {phantom.name}, camera {args.width_px}x{args.height_px} px")
    camera = sim_camera(env_cfg, args.width_px, args.height_px)
    return SimPlatform(phantom, camera=camera, limits=env_cfg.task.limits)


def _start_emulators(
    args: argparse.Namespace, config: Any, stack: contextlib.ExitStack, out: Path
) -> tuple[Any, Any]:
    """Start the emulator the config's driver talks to, backed by a SimPlatform; returns the
    config pointing at it and the simulated camera (a ``SimFrameSource``)."""
    from kvd.hardware import emulators
    from kvd.hardware.camera import BenchCameraConfig
    from kvd.hardware.config import BenchConfig, CalibrationConfig, save_bench_config
    from kvd.sim import CameraConfig, SimPlatform

    written = config is None
    if config is None:
        config = BenchConfig(
            calibration=CalibrationConfig(width_px=args.width_px, height_px=args.height_px)
        )
    cal = config.calibration
    phantom = _phantom(args.phantom)
    sim = SimPlatform(
        phantom,
        camera=CameraConfig(width_px=cal.width_px, height_px=cal.height_px),
        limits=config.limits,
        motor=config.robot.motor,
    )
    wire = emulators.SimWire(sim)
    sim_cal = wire.calibration
    # The emulated robot's odometry never learns that the simulated wire refused a pull (it
    # cannot be withdrawn past the rod's shortest inserted length); a d_b beyond that would
    # leave the wire short of the start after retraction. Keep d_b where the wire can follow.
    room_mm = float(sim.rod.inserted_mm - sim.rod.config.min_inserted_mm) - 0.5
    if config.limits.backward_range_mm > room_mm:
        limits = dataclasses.replace(config.limits, backward_range_mm=max(room_mm, 0.5))
        print(
            f"emulate: backward range d_b {config.limits.backward_range_mm:g} -> "
            f"{limits.backward_range_mm:.1f} mm (what the simulated wire can be withdrawn)"
        )
        config = dataclasses.replace(config, limits=limits)
    if config.driver == "console":
        console = stack.enter_context(
            emulators.ConsoleEmulator(
                wire,
                config.robot.motor,
                time_scale=args.time_scale,
                key_file=config.console.key_file,  # the emulated console holds the bench key
                insecure_kvdc1=config.console.insecure_kvdc1,
                limits=config.limits,
            )
        )
        link = dataclasses.replace(config.console, host=console.host, port=console.port)
        config = dataclasses.replace(config, console=link)
        where = f"console emulator on {console.host}:{console.port}"
    else:
        robot = stack.enter_context(
            emulators.RobotEmulator(
                wire,
                config.robot.motor,
                time_scale=args.time_scale,
                watchdog_ms=_EMULATED_WATCHDOG_MS,
                protocol=config.robot.protocol,
                limits=config.limits,
            )
        )
        timeouts = {
            k: max(getattr(config.robot, k), v) for k, v in _EMULATED_ROBOT_TIMEOUTS_MS.items()
        }
        timeouts["watchdog_ms"] = max(config.robot.watchdog_ms, _EMULATED_WATCHDOG_MS)
        link = dataclasses.replace(config.robot, port=robot.port, **timeouts)
        config = dataclasses.replace(config, robot=link)
        where = f"robot firmware emulator on {robot.port}"
    targets = dict(config.targets_px) or {
        name: tuple(float(v) for v in sim_cal.mm_to_px(np.asarray(xyz)[:2]))
        for name, xyz in phantom.targets_mm.items()
    }
    # The emulator's own wire may be read for the start tip: it stands in for the operator
    # who looks at the bench once and writes the start tip into bench.yaml.
    start_tip = config.start_tip_px or tuple(float(v) for v in sim.ground_truth().tip_px)
    sheath = config.sheath_px or tuple(float(v) for v in sim.sheath_px)
    config = dataclasses.replace(
        config,
        camera=BenchCameraConfig(kind="none", record_dir=config.camera.record_dir),
        calibration=CalibrationConfig(
            sim_cal.mm_per_px, sim_cal.origin_mm, sim_cal.width_px, sim_cal.height_px
        ),
        targets_px=targets,
        start_tip_px=start_tip,
        sheath_px=sheath,
    )
    print(
        f"emulate: {where}, simulated camera {sim_cal.width_px}x{sim_cal.height_px} px on {phantom.name}"
    )
    if written:
        print(f"wrote {save_bench_config(config, out / 'emulated_bench.yaml')}")
    return config, emulators.SimFrameSource(wire)


def _bench_platform(
    args: argparse.Namespace,
    stack: contextlib.ExitStack,
    out: Path,
    env_cfg: EnvConfig,
    target: str,
    overrides: dict[str, Any],
) -> tuple[Any, Any]:
    """The connected bench (emulators started first with --emulate) and its config; adds the
    bench's target pixel and movement range to the env ``overrides``."""
    config, frame_source = load_bench(args, stack, out)
    bench_env_overrides(config, env_cfg, target, overrides)
    # The bench config's perception weights, unless given on the command line.
    overrides.update(
        {
            k: v
            for k, v in _env_overrides(args, target, overrides["max_episode_steps"], config).items()
            if k in ("detector_weights", "segmenter_weights")
        }
    )
    return connect_bench(config, frame_source, stack, out), config


def load_bench(args: argparse.Namespace, stack: contextlib.ExitStack, out: Path) -> tuple[Any, Any]:
    """The bench config of ``--config`` (with ``--emulate``: the emulators started, the config
    pointing at them) and the emulated camera (None for a real bench)."""
    from kvd.hardware.config import load_bench_config

    if args.config is None and not args.emulate:
        raise _SetupError("--platform bench needs --config bench.yaml (or --emulate)")
    try:
        config = load_bench_config(args.config) if args.config is not None else None
    except (FileNotFoundError, ValueError) as exc:
        raise _SetupError(str(exc)) from exc
    frame_source = None
    if args.emulate:
        config, frame_source = _start_emulators(args, config, stack, out)
    assert config is not None
    return config, frame_source


def bench_env_overrides(
    config: Any, env_cfg: EnvConfig, target: str, overrides: dict[str, Any]
) -> None:
    """Check a policy's action scale against the bench's per-step limits and add the bench's
    target pixel and movement range to the env ``overrides`` (flat env field names)."""
    lim, task = config.limits, env_cfg.task
    if (
        lim.max_translation_mm < task.max_translation_mm
        or lim.max_rotation_deg < task.max_rotation_deg
    ):
        raise _SetupError(
            f"the bench's per-step limits (S {lim.max_translation_mm:g} mm, R "
            f"{lim.max_rotation_deg:g} deg) are below the policy's action scale (S "
            f"{task.max_translation_mm:g} mm, R {task.max_rotation_deg:g} deg)"
        )
    try:
        overrides["target_px"] = config.target_px(target)
    except ValueError as exc:
        raise _SetupError(str(exc)) from exc
    # Algorithm 1's movement range [-d_b, d_f] is the bench's own safety range.
    overrides["forward_range_mm"] = lim.forward_range_mm
    overrides["backward_range_mm"] = lim.backward_range_mm


def connect_bench(config: Any, frame_source: Any, stack: contextlib.ExitStack, out: Path) -> Any:
    """Open and connect the :class:`BenchPlatform` (command log under ``out``); the ``stack``
    closes it (stopping the motors), also on errors and Ctrl-C."""
    from kvd.hardware.platform import BenchPlatform

    config = dataclasses.replace(config, log_path=str(out / "bench_log.jsonl"))
    bench = BenchPlatform(config, frame_source=frame_source)
    stack.callback(bench.close)  # stops the motors, also on errors and Ctrl-C
    print(f"bench: {config.driver}; command log {config.log_path}")
    bench.connect()
    return bench


# ----------------------------------------------------------------------------- the command


def _fmt_px(xy: Any) -> str:
    return "(-, -)" if xy is None else f"({xy[0]:.0f}, {xy[1]:.0f})"


def _progress_line(event: Any, max_steps: int) -> str:
    r = event.record
    flags = [
        name
        for name, on in (
            ("stalled", r.get("stalled")),
            ("refused", r.get("out_of_range")),
            ("tip lost", not r.get("tip_detected", True)),
            ("reached", r.get("is_success")),
        )
        if on
    ]
    return (
        f"step {event.step}/{max_steps}: action {r['commanded_translation_mm']:+6.1f} mm "
        f"{r['commanded_rotation_deg']:+6.1f} deg, tip {_fmt_px(r.get('tip_px'))} px, "
        f"{r['distance_to_target_px']:.0f} px to target, reward {event.reward:+.3f}"
        + (f" [{', '.join(flags)}]" if flags else "")
    )


def check_start_tip(reset_info: dict[str, Any], bench_config: Any) -> None:
    """Pre-flight check of the bench: the tip detected at reset must lie within the
    configured tolerance of ``start_tip_px`` (when the config sets one).

    Raises:
        RuntimeError: The tip is elsewhere (nothing has moved yet).
    """
    if bench_config.start_tip_px is None:
        return
    d = float(np.hypot(*(np.asarray(reset_info["tip_px"]) - bench_config.start_tip_px)))
    if d > bench_config.start_tip_tolerance_px:
        raise RuntimeError(
            f"tip detected at {_fmt_px(reset_info['tip_px'])} px, {d:.0f} px from the "
            f"configured start tip {_fmt_px(bench_config.start_tip_px)} (tolerance "
            f"{bench_config.start_tip_tolerance_px:g} px): not moving; check the "
            "camera, the calibration and start_tip_px"
        )


def _run(args: argparse.Namespace) -> int:
    from kvd.hardware.errors import HardwareError

    try:
        return _run_checked(args)
    except _SetupError as exc:
        print(f"kvd run: {exc}", file=sys.stderr)
        return 2
    except HardwareError as exc:  # connecting failed: nothing moved; the motors are stopped
        print(f"kvd run: bench: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 3


def _env_overrides(
    args: argparse.Namespace,
    target: str,
    max_steps: int,
    bench_config: Any = None,
    log: bool = True,
) -> dict[str, Any]:
    """Env settings of the run by flat field name (:func:`kvd.config.migrate.flat_overrides`):
    target, episode length, start, perception
    (``--seg-weights`` / ``--tip-weights``, else the bench config's, else the shipped)."""
    from kvd.perception.weights import resolve_weights

    try:
        weights = resolve_weights(args.seg_weights, args.tip_weights, bench_config)
    except FileNotFoundError as exc:
        raise _SetupError(str(exc)) from exc
    overrides: dict[str, Any] = {
        "target": target,
        "max_episode_steps": max_steps,
        "initial_rotation_deg": abs(args.initial_rotation_deg),
        "tip_source": "oracle" if args.tip == "oracle" else "detector",
        "detector_weights": str(weights.tip),
        "segmenter_weights": None,  # None: the sim's lumen mask (--segmenter oracle)
    }
    if args.segmenter == "frunet":
        overrides["segmenter_weights"] = str(weights.seg)
    if log and (args.tip != "oracle" or args.segmenter == "frunet"):
        print(weights.describe())
    return overrides


def _retract_at_end(platform: Any, odometry0_mm: float | None, step_mm: float) -> tuple[Any, str]:
    """Book any motion cut short (bench: from the robot's odometry), then retract to the start.

    Returns:
        ``(Retraction or None, error text)``; hardware errors are reported, not raised (the
        motors are stopped when the bench closes).
    """
    from kvd.evaluation.rollout import retract

    try:
        if odometry0_mm is not None:
            fix = platform.resync_translation(odometry0_mm)
            if fix:
                print(f"bench: booked {fix:+.3f} mm of a motion cut short (robot odometry)")
        return retract(platform, step_mm), ""
    except Exception as exc:
        return None, f"{type(exc).__name__}: {exc}"


def _run_checked(args: argparse.Namespace) -> int:
    from kvd.agents.loading import load_policy, make_run_env
    from kvd.evaluation.rollout import PlatformTap, run_episode
    from kvd.evaluation.video import FrameRecorder

    if args.emulate and args.platform != "bench":
        raise _SetupError("--emulate belongs to --platform bench")
    if args.platform == "bench" and (args.tip == "oracle" or args.segmenter == "oracle"):
        raise _SetupError("--tip oracle / --segmenter oracle need the simulator (--platform sim)")
    from kvd.device import DeviceError, resolve_device

    try:
        device = resolve_device(args.device)
    except DeviceError as exc:
        raise _SetupError(f"--{exc}") from exc
    try:
        policy = load_policy(args.policy, device)
    except (FileNotFoundError, ValueError) as exc:
        raise _SetupError(str(exc)) from exc
    tc = policy.config
    target = args.target or (tc.target if tc.target in TARGETS else None)
    if target is None:
        raise _SetupError(
            "the policy was trained on any target (one policy for all three): choose one with "
            "--target LSA|LCA|BCA"
        )
    env_cfg = tc.env
    max_steps = args.max_steps or env_cfg.task.max_episode_steps
    if not 1 <= max_steps <= 100_000:
        raise _SetupError(f"--max-steps must be in [1, 100000], got {max_steps}")
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    print(
        f"policy: {policy.model_path} (variant {tc.variant.name}, "
        f"encoder {env_cfg.observation.encoder}, "
        f"trained on {tc.target}); target {target}; {args.platform}"
    )
    overrides = _env_overrides(args, target, max_steps, log=args.platform == "sim")
    with contextlib.ExitStack() as stack:
        bench_config = None
        if args.platform == "sim":
            platform = _sim_platform(args, env_cfg)
        else:
            platform, bench_config = _bench_platform(args, stack, out, env_cfg, target, overrides)
        tap = PlatformTap(platform)
        try:
            env = make_run_env(policy, tap, device=device, **overrides)
        except ValueError as exc:
            raise _SetupError(str(exc)) from exc
        stack.callback(env.close)
        unwrapped = env.unwrapped
        rec = FrameRecorder(None if args.no_frames else out, args.video_width_px, args.show)
        state: dict[str, Any] = {"trajectory": None, "odometry0_mm": None}
        s_mm = float(env_cfg.task.max_translation_mm)

        def on_reset(traj: Any, frame: np.ndarray | None) -> None:
            state["trajectory"] = traj
            info = traj.reset_info
            path = unwrapped.path
            print(
                f"reset: tip {_fmt_px(info['tip_px'])} px, target {_fmt_px(info['target_px'])} "
                f"px, BDA-star path {path.length_px:.0f} px, "
                f"{info['distance_to_target_px']:.0f} full-res px to target, "
                f"knowledge {info.get('compute_ms', info['reset_ms']) / 1000:.1f} s"
            )
            rec.add(frame, info, path.resampled_px, f"{target}: start")
            if bench_config is not None:  # the device's own odometry at the start of the range
                state["odometry0_mm"] = platform.odometry_mm()
            if bench_config is not None:
                check_start_tip(info, bench_config)

        def on_step(event: Any) -> None:
            print(_progress_line(event, max_steps), flush=True)
            label = f"{target}: step {event.step}, {event.record['distance_to_target_px']:.0f} px"
            rec.add(event.frame, event.record, unwrapped.path.resampled_px, label)

        error: BaseException | None = None
        traj = None
        try:
            traj = run_episode(
                env,
                policy,
                deterministic=True,
                on_step=on_step,
                on_reset=on_reset,
                seed=args.seed,
                meta={"policy": str(policy.model_path), "variant": tc.variant, "target": target},
            )
        except KeyboardInterrupt as exc:
            print("interrupted: stopping and retracting", file=sys.stderr)
            error = exc
        except Exception as exc:  # any failure mid-episode: retract, report, exit non-zero
            print(f"kvd run: episode aborted: {type(exc).__name__}: {exc}", file=sys.stderr)
            error = exc
        retraction, retraction_error = _retract_at_end(platform, state["odometry0_mm"], s_mm)
        if traj is None:
            traj = state["trajectory"]  # partial (aborted) episode, or None if reset failed
        video = rec.finish()
        _report(args, out, traj, retraction, retraction_error, error, video, bench_config)
    if error is not None:
        return 130 if isinstance(error, KeyboardInterrupt) else 3
    if retraction is None or not retraction.complete:
        return 3
    return 0 if traj is not None and traj.success else 1


def _report(
    args: argparse.Namespace,
    out: Path,
    traj: Any,
    retraction: Any,
    retraction_error: str,
    error: BaseException | None,
    video: Path | None,
    bench_config: Any,
) -> None:
    if retraction is not None:
        back = (
            "back at the start"
            if retraction.complete
            else f"NOT at the start: {retraction.message}"
        )
        print(
            f"retraction: {retraction.moves} moves, {retraction.translation_mm:+.1f} mm, motor "
            f"{retraction.motor_time_ms / 1000:.2f} s; {back} "
            f"(accumulated {retraction.remaining_mm:+.2f} mm)"
        )
    else:
        print(f"retraction FAILED: {retraction_error}; motors stopped")
    if traj is None:
        return
    traj.meta.update(
        platform=args.platform,
        emulated=bool(args.emulate),
        aborted=None if error is None else f"{type(error).__name__}: {error}",
        retraction=None if retraction is None else dataclasses.asdict(retraction),
        retraction_error=retraction_error or None,
    )
    s = traj.summary()
    dist = s["final_distance_to_target_px"]
    dist_mm = s["final_distance_to_target_mm"]
    print(
        f"summary: {'success' if s['success'] else 'target not reached'} in {s['steps']} steps, "
        f"final distance {dist if dist is None else round(dist)} full-res px"
        + ("" if dist_mm is None else f" ({dist_mm:.1f} mm)")
        + f", reward {s['total_reward']:+.2f}"
    )
    print(
        f"movement: {s['translation_travel_mm']:.1f} mm travelled (net "
        f"{s['net_translation_mm']:+.1f} mm), {s['rotation_travel_deg']:.0f} deg turned"
    )
    print(
        f"procedure time: {s['procedure_time_s']:.1f} s = motor {s['motor_time_ms'] / 1000:.1f} s "
        f"+ perception/planning/policy {s['compute_ms'] / 1000:.1f} s"
    )
    print(f"wrote {traj.save(out / 'trajectory.json')}")
    if video is not None:
        print(f"wrote {out / 'frames'}/ ({traj.n_steps + 1} frames) and {video}")
    if bench_config is not None and bench_config.log_path:
        print(f"wrote {bench_config.log_path}")
