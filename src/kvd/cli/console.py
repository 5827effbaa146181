"""``kvd console``: the operator console in the browser (live view, teleoperation, trials)."""

from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import ipaddress
import sys
from pathlib import Path
from typing import Any

from kvd.cli.run import _SetupError
from kvd.config import EnvConfig, RandomizationConfig
from kvd.constants import TARGETS
from kvd.seeds import TRAINING_EVAL_EPISODE_SEED

#: Trials are test episodes: their reset seeds stay below the training evaluations'.
TEST_EPISODE_SEEDS = TRAINING_EVAL_EPISODE_SEED


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the top-level ``kvd console`` command."""
    p = subparsers.add_parser(
        "console",
        help="operator console in the browser: live view, teleoperation, autonomous trials",
        description=(
            "Serve the master-slave console of the paper's efficiency test as a local web page: "
            "the live camera view with switchable overlays (segmentation contour, BDA-star "
            "path, tip and trail, target), keyboard and gamepad teleoperation through the "
            "platform's safety guard, a STOP button (and Esc), autonomous KVD trials with the "
            "chosen policy, and every trial saved to the session folder (JSON, and a Minari "
            "episode). Listens on 127.0.0.1; the printed URL carries the access token. Ctrl-C "
            "stops the robot, saves the running trial and retracts the wire."
        ),
    )
    p.add_argument("--platform", choices=("sim", "bench"), default="sim")
    p.add_argument(
        "--phantom",
        default="arch-I",
        help="sim/emulate: arch-I, arch-II, arch-III, bovine, random:SEED",
    )
    p.add_argument("--config", type=Path, default=None, help="bench: bench.yaml")
    p.add_argument(
        "--emulate",
        action="store_true",
        help="bench: start the robot/console and camera emulators backed by the simulator",
    )
    p.add_argument(
        "--policy",
        action="append",
        default=None,
        metavar="P",
        help="a policy for autonomous trials: a `kvd train` run folder, .zip or exported .pt "
        "(any target), or a shipped set `state` / `kvd` (one per target); repeat for more "
        "(default: both shipped sets)",
    )
    p.add_argument("--out", type=Path, default=Path("kvd_out/console"), help="sessions folder")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default: local only)")
    p.add_argument("--port", type=int, default=8900, help="port (0: any free one)")
    p.add_argument("--width-px", type=int, default=2448, help="sim/emulate: camera width")
    p.add_argument("--height-px", type=int, default=2048, help="sim/emulate: camera height")
    p.add_argument(
        "--time-scale",
        type=float,
        default=1.0,
        help="sim/emulate: wall time per motor time (1: the robot's pace; 0: as fast as it computes)",
    )
    p.add_argument("--tip", choices=("yolo", "oracle"), default="yolo", help="oracle: sim only")
    p.add_argument(
        "--segmenter", choices=("frunet", "oracle"), default="frunet", help="oracle: sim only"
    )
    # Issue 20 adds --seg-weights / --tip-weights here (run.py's _env_overrides reads them).
    p.set_defaults(seg_weights=None, tip_weights=None)
    p.add_argument(
        "--initial-rotation-deg",
        type=float,
        default=0.0,
        help="draw each trial's start rotation in +-this (0: start as the wire lies)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help=f"reset seed of the first trial (< {TEST_EPISODE_SEEDS})",
    )
    p.add_argument("--fps", type=float, default=10.0, help="live frames per second while idle")
    p.add_argument("--view-width-px", type=int, default=1224, help="width of the live view")
    p.add_argument("--jog-mm", type=float, default=4.0, help="push/pull per increment at 100 %%")
    p.add_argument("--jog-deg", type=float, default=30.0, help="rotation per increment at 100 %%")
    p.add_argument(
        "--chunk-mm",
        type=float,
        default=2.0,
        help="moves run in chunks of this much so STOP acts within one (0: whole moves)",
    )
    p.add_argument("--no-demos", action="store_true", help="record no Minari demonstrations")
    p.set_defaults(func=_console)


def _policy_choices(specs: list[str] | None) -> list[Any]:
    from kvd.cli.demo import POLICY_SETS, shipped_policy_path
    from kvd.console import PolicyChoice

    if specs is None:
        specs = [
            name for name in ("state", "kvd") if shipped_policy_path("LSA", None, name).is_file()
        ]
    out = []
    for spec in specs:
        if spec in POLICY_SETS:
            paths = {t: shipped_policy_path(t, None, spec) for t in TARGETS}
            missing = [str(p) for p in paths.values() if not p.is_file()]
            if missing:
                raise _SetupError(f"--policy {spec}: shipped files missing: {', '.join(missing)}")
            out.append(PolicyChoice(spec, dict(paths)))
            continue
        path = Path(spec)
        if not path.exists():
            raise _SetupError(
                f"--policy {spec}: no such file or folder (give a run folder, .zip, .pt, or "
                f"one of {sorted(POLICY_SETS)})"
            )
        name = path.stem if path.is_file() else path.name
        if any(c.name == name for c in out):
            name = str(path)
        out.append(PolicyChoice(name, {"*": path}))
    return out


def _manual_env(choices: list[Any]) -> EnvConfig:
    """The env config of manual trials: that of the first policy given by path (so operator
    and policy demonstrations share one observation space), in test mode as the policy's own
    trials (the session's platform, no training phantoms, no domain randomization), else the
    default nav env."""
    for c in choices:
        if "*" in c.paths:
            from kvd.agents.loading import load_policy  # torch and SB3

            try:
                env = load_policy(c.paths["*"]).config.env
            except (FileNotFoundError, ValueError) as exc:
                raise _SetupError(f"--policy {c.paths['*']}: {exc}") from exc
            return env.replace(
                phantoms={"seeds": None, "pool": None}, randomization=RandomizationConfig()
            )
    return EnvConfig()


def _check_host(host: str) -> None:
    try:
        loopback = ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = host == "localhost"
    if not loopback:
        print(
            f"WARNING: listening on {host}, not only on this machine: anyone who can reach it "
            "and has the token can move the robot, and the link is not encrypted (prefer an "
            "SSH tunnel to 127.0.0.1).",
            file=sys.stderr,
        )


def _console(args: argparse.Namespace) -> int:
    from kvd.hardware.errors import HardwareError

    try:
        return _console_checked(args)
    except _SetupError as exc:
        print(f"kvd console: {exc}", file=sys.stderr)
        return 2
    except ImportError as exc:
        print(f"kvd console: {exc}", file=sys.stderr)
        return 2
    except HardwareError as exc:
        print(f"kvd console: bench: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 3


def _console_checked(args: argparse.Namespace) -> int:
    import numpy as np

    from kvd.cli.run import (
        _env_overrides,
        _sim_platform,
        bench_env_overrides,
        check_start_tip,
        connect_bench,
        load_bench,
    )
    from kvd.console import ChunkConfig, ConsoleConfig, ConsoleSession

    if args.emulate and args.platform != "bench":
        raise _SetupError("--emulate belongs to --platform bench")
    if args.platform == "bench" and (args.tip == "oracle" or args.segmenter == "oracle"):
        raise _SetupError("--tip oracle / --segmenter oracle need the simulator (--platform sim)")
    if args.platform == "bench" and args.config is None and not args.emulate:
        raise _SetupError("--platform bench needs --config bench.yaml (or --emulate)")
    if not 0 <= args.seed < TEST_EPISODE_SEEDS:
        raise _SetupError(
            f"--seed must be in [0, {TEST_EPISODE_SEEDS}) (the test episodes' seeds; the "
            f"others are the training evaluations' and validation's), got {args.seed}"
        )
    if not 0 <= args.port <= 65535:
        raise _SetupError(f"--port must be in [0, 65535], got {args.port}")
    try:
        config = ConsoleConfig(
            jog_translation_mm=args.jog_mm,
            jog_rotation_deg=args.jog_deg,
            live_fps=args.fps,
            view_width_px=args.view_width_px,
            first_seed=args.seed,
            chunk=ChunkConfig(
                chunk_mm=args.chunk_mm,
                chunk_deg=5.0 * args.chunk_mm,
                time_scale=args.time_scale if args.platform == "sim" else 0.0,
            ),
        )
    except ValueError as exc:
        raise _SetupError(str(exc)) from exc
    from kvd.console.app import bind, create_app, new_token, server_url

    choices = _policy_choices(args.policy)
    manual_env = _manual_env(choices)
    session_dir = args.out / _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = _env_overrides(args, "LSA", 1)
    for key in ("target", "max_episode_steps"):
        base.pop(key)
    demos = None
    if not args.no_demos:
        from kvd.console.demos import DemonstrationWriter

        demos = DemonstrationWriter(session_dir / "minari", session_dir.name)
    with contextlib.ExitStack() as stack:
        info: dict[str, Any] = {"platform": args.platform, "tip": args.tip}
        if args.platform == "sim":
            platform = _sim_platform(args, manual_env)
            cal = platform.calibration
            phantom = platform.phantom
            info["phantom"] = phantom.name
            targets_px = {}
            for n, xyz in phantom.targets_mm.items():
                u, v = cal.mm_to_px(np.asarray(xyz)[:2])
                targets_px[n] = (float(u), float(v))
            limits = platform.limits
            start_check = None
            env_overrides = lambda target, env_cfg: dict(base)  # noqa: E731
        else:
            session_dir.mkdir(parents=True, exist_ok=True)
            bench_cfg, frame_source = load_bench(args, stack, session_dir)
            platform = connect_bench(bench_cfg, frame_source, stack, session_dir)
            info["emulated"] = bool(args.emulate)
            targets_px = dict(bench_cfg.targets_px)
            limits = bench_cfg.limits
            manual_env = manual_env.replace(
                task={
                    "forward_range_mm": limits.forward_range_mm,
                    "backward_range_mm": limits.backward_range_mm,
                }
            )

            def start_check(reset_info: dict[str, Any]) -> None:
                check_start_tip(reset_info, bench_cfg)

            def env_overrides(target: str, env_cfg: EnvConfig) -> dict[str, Any]:
                over = dict(base)
                try:
                    bench_env_overrides(bench_cfg, env_cfg, target, over)
                except _SetupError as exc:
                    raise ValueError(str(exc)) from exc
                return over

        task = manual_env.task
        manual_env = manual_env.replace(
            task={
                "max_translation_mm": min(task.max_translation_mm, limits.max_translation_mm),
                "max_rotation_deg": min(task.max_rotation_deg, limits.max_rotation_deg),
            }
        )
        session = ConsoleSession(
            platform,
            session_dir,
            manual_env=manual_env,
            env_overrides=env_overrides,
            policies=choices,
            config=config,
            demos=demos,
            info=info,
            start_check=start_check,
            targets_px=targets_px,
            limits=limits,
        )
        stack.callback(session.close)  # stop, save the running trial, retract
        token = new_token()
        try:
            sock = bind(args.host, args.port)
        except OSError as exc:
            raise _SetupError(
                f"cannot listen on {args.host}:{args.port}: {exc} (try --port 0)"
            ) from exc
        _check_host(args.host)
        app = create_app(session, token)
        print(f"session: {session_dir}")
        print("policies: " + (", ".join(c.name for c in choices) or "none (manual trials only)"))
        print(f"open {server_url(sock, args.host, token)}")
        print("Ctrl-C stops the robot, saves the running trial and retracts the wire", flush=True)
        import uvicorn

        server = uvicorn.Server(
            uvicorn.Config(app, log_level="warning", lifespan="off", ws_ping_interval=None)
        )
        try:
            server.run(sockets=[sock])
        except KeyboardInterrupt:  # uvicorn re-raises the Ctrl-C it shut down on
            pass
        print("kvd console: stopping, saving and retracting", flush=True)
    print(f"trials: {session_dir / 'trials'}  (kvd table --trials {session_dir})")
    return 0
