"""Soak test of the simulated and the emulated bench: long random runs, faults injected.

1. Sim: ``--actions`` random full-range actions over ``--phantoms`` random phantoms (seeds
   below 10000, drawn from ``--seed``), physics only, a reset every 50 actions; counts
   non-finite results (NaN in the report or the rod) and the largest wall penetration.
2. Emulated robot: ``--round-trips`` MOVE/ROT round trips (``SerialRobot.move``) through the
   firmware emulator on a pty, with a fault injected into a share (``--fault-rate``) of them:
   a garbled reply, a dropped reply, a muted link for one move, replies split in two
   chunks, or line noise on the command (1-3 bits flipped in what the firmware receives).
   After a move that ended in an error the host reads the firmware's odometry (STAT) and
   carries on; a round trip counts as recovered when the link worked again after it and
   host and firmware agree on the position.

Prints ``key: value`` lines: ``actions``, ``nan_count``, ``max_penetration_mm``,
``frames_sent``, ``frames_corrupted``, ``corrupted_executed`` (must be 0), ``recovered``,
``wall_s``, and a few more. Long: run it with ``nice``.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

EPISODE_ACTIONS = 50
FAULTS = ("garble", "drop", "mute", "split", "line_noise")


def soak_sim(n_actions: int, n_phantoms: int, seed: int, progress: bool = True) -> dict[str, float]:
    """Random actions on random phantoms: non-finite results and penetration."""
    from tqdm import tqdm

    from kvd.phantom import Phantom
    from kvd.sim import CameraConfig, SimPlatform

    rng = np.random.default_rng(seed)
    seeds = rng.choice(np.arange(1, 10_000), size=n_phantoms, replace=False)  # < 10000: ours
    per_phantom = [
        n_actions // n_phantoms + (k < n_actions % n_phantoms) for k in range(n_phantoms)
    ]
    nan_count = errors = refused = stalled = 0
    max_pen = max_stretch = 0.0
    physics_s = build_s = 0.0
    bar = tqdm(total=n_actions, desc="sim", unit="action", disable=not progress)
    for phantom_seed, count in zip(seeds, per_phantom, strict=True):
        t0 = time.perf_counter()
        platform = SimPlatform(
            Phantom.random(int(phantom_seed)), camera=CameraConfig(width_px=256, height_px=214)
        )
        build_s += time.perf_counter() - t0
        lim = platform.limits
        for k in range(count):
            if k % EPISODE_ACTIONS == 0:
                platform.reset(seed=int(rng.integers(2**31)))
            t_mm = float(rng.uniform(-lim.max_translation_mm, lim.max_translation_mm))
            r_deg = float(rng.uniform(-lim.max_rotation_deg, lim.max_rotation_deg))
            if not lim.in_range(platform.accumulated_translation_mm + t_mm):
                t_mm = -t_mm  # keep it a real move
            t0 = time.perf_counter()
            try:
                report = platform.move(t_mm, r_deg)
            except Exception:  # counted: a soak must see every failure, not stop at it
                errors += 1
                platform.reset(seed=int(rng.integers(2**31)))
                continue
            finally:
                physics_s += time.perf_counter() - t0
                bar.update(1)
            values = [report.translation_mm, report.rotation_deg, *report.extra.values()]
            finite = all(math.isfinite(v) for v in values)
            finite = finite and bool(np.isfinite(platform.rod.nodes_mm).all())
            nan_count += int(not finite)
            refused += int(report.refused)
            stalled += int(report.stalled)
            max_pen = max(max_pen, report.extra.get("max_penetration_mm", 0.0))
            max_stretch = max(max_stretch, report.extra.get("max_stretch", 0.0))
    bar.close()
    return {
        "actions": n_actions,
        "phantoms": n_phantoms,
        "nan_count": nan_count,
        "sim_errors": errors,
        "max_penetration_mm": max_pen,
        "max_stretch": max_stretch,
        "stalled_moves": stalled,
        "refused_moves": refused,
        "physics_actions_per_s": n_actions / max(physics_s, 1e-9),
        "phantom_build_s": build_s,
    }


def soak_robot(
    n_trips: int, fault_rate: float, seed: int, time_scale: float, progress: bool = True
) -> dict[str, float]:
    """MOVE/ROT round trips through the firmware emulator with faults injected."""
    from tqdm import tqdm

    from kvd.hardware.emulators import RobotEmulator
    from kvd.hardware.errors import HardwareError
    from kvd.hardware.robot import RobotConfig, SerialRobot

    rng = np.random.default_rng(seed)
    fast = dict(reply_timeout_ms=80.0, done_margin_ms=300.0, poll_interval_ms=20.0)
    faults = dict.fromkeys(FAULTS, 0)
    failed = recovered = unrecovered = 0
    worst_mismatch_mm = 0.0
    with RobotEmulator(time_scale=time_scale, seed=seed) as emu:
        robot = SerialRobot(RobotConfig(port=emu.port, watchdog_ms=200.0, **fast))
        robot.connect()
        lim = robot.guard.limits
        bar = tqdm(range(n_trips), desc="robot", unit="trip", disable=not progress)
        for _ in bar:
            fault = str(rng.choice(FAULTS)) if rng.random() < fault_rate else None
            if fault is not None:
                faults[fault] += 1
            emu.garble_next = int(fault == "garble")
            emu.drop_next = int(fault == "drop")
            emu.mute = fault == "mute"
            emu.split_replies = fault == "split"
            emu.garble_rx_next = int(fault == "line_noise")
            t_mm = float(rng.uniform(-lim.max_translation_mm, lim.max_translation_mm))
            if not lim.in_range(robot.accumulated_translation_mm + t_mm):
                t_mm = -t_mm
            r_deg = float(rng.uniform(-lim.max_rotation_deg, lim.max_rotation_deg))
            try:
                robot.move(t_mm, r_deg)
                ok = True
            except HardwareError:
                ok = False
                failed += 1
            emu.mute = emu.split_replies = False
            emu.garble_next = emu.drop_next = emu.garble_rx_next = 0
            # Book what the firmware says it did (as BenchPlatform.resync_translation does).
            try:
                position_mm = robot.status().position_mm
            except HardwareError:
                position_mm = None
            if position_mm is not None and not ok:
                robot.guard.accumulated_translation_mm = position_mm
            mismatch = (
                math.inf
                if position_mm is None
                else abs(position_mm - robot.accumulated_translation_mm)
            )
            worst_mismatch_mm = max(worst_mismatch_mm, mismatch)
            if fault is not None:
                if mismatch <= 5e-3:  # the firmware reports 3 decimals
                    recovered += 1
                else:
                    unrecovered += 1
            bar.set_postfix(failed=failed, recovered=recovered)
        frames_sent = robot.frames_sent
        robot.disconnect()
        return {
            "round_trips": n_trips,
            **{f"faults_{k}": v for k, v in faults.items()},
            "frames_sent": frames_sent,
            "frames_corrupted": emu.rx_garbled + emu.replies_garbled,
            "corrupted_accepted": emu.garbled_accepted,
            "corrupted_executed": emu.garbled_executed,
            "moves_failed": failed,
            "recovered": recovered,
            "unrecovered": unrecovered,
            "max_odometry_mismatch_mm": worst_mismatch_mm,
            "firmware_refused_limits": emu.refused_limits,
        }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--actions", type=int, default=100_000)
    parser.add_argument("--phantoms", type=int, default=100)
    parser.add_argument("--round-trips", type=int, default=10_000)
    parser.add_argument("--fault-rate", type=float, default=0.2, help="share of faulted trips")
    parser.add_argument("--time-scale", type=float, default=0.001, help="emulated motor speed-up")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args()
    if not 1 <= args.phantoms <= args.actions:
        parser.error("need 1 <= --phantoms <= --actions")

    import logging

    import cv2

    cv2.setNumThreads(1)
    # The driver logs every STOP a muted link leaves unanswered; the counts below say it all.
    logging.getLogger("kvd.hardware").setLevel(logging.ERROR)
    t0 = time.perf_counter()
    sim = soak_sim(args.actions, args.phantoms, args.seed, not args.no_progress)
    sim_s = time.perf_counter() - t0
    robot = soak_robot(
        args.round_trips, args.fault_rate, args.seed, args.time_scale, not args.no_progress
    )
    wall_s = time.perf_counter() - t0
    for key, value in {**sim, "sim_wall_s": sim_s, **robot, "wall_s": wall_s}.items():
        print(f"{key}: {value:.4f}" if isinstance(value, float) else f"{key}: {value}")


if __name__ == "__main__":
    main()
