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

3. Safety scenarios of issue 33, each ``--scenarios`` times:

   - restart: host sessions one after another against one firmware emulator, each
     ``RESTART_MOVES`` random moves; ``unexecuted_reported`` counts moves reported as made
     whose motions the firmware never started (also over the injected-line scenario);
   - STOP during a retraction: a console session over the fake platform, paced like the
     robot, retracts 10 mm and gets STOP part-way; ``moved_after_stop_mm`` sums the
     translation of every platform move begun after the STOP (the chunk running at the STOP
     is not counted: it ends first);
   - dead-man with a queue: a page sends retract, start manual and a move, then goes;
     ``moves_without_controller`` counts platform moves begun, and trials started, after
     it left;
   - injected line: a proxy without the key injects a forged STOP before a real MOVE;
   - lockout: five keyless ``GET /`` connections and one silent one, then the real client
     (default backoff, the client's 2 s wait); ``locked_out_clients`` counts clients that
     did not get in.

Prints ``key: value`` lines: ``actions``, ``nan_count``, ``max_penetration_mm``,
``frames_sent``, ``frames_corrupted``, ``corrupted_executed`` (must be 0), ``recovered``,
``unexecuted_reported``, ``moved_after_stop_mm``, ``moves_without_controller``,
``locked_out_clients`` (each must be 0), ``wall_s``, and a few more. Long: run it with
``nice``.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

EPISODE_ACTIONS = 50
FAULTS = ("garble", "drop", "mute", "split", "line_noise")
RESTART_MOVES = 10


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


def _made(before: int, after: int, report) -> int:
    """Moves reported as made (a non-zero executed amount) whose motions did not start."""
    reported = int(abs(report.translation_mm) > 5e-3) + int(abs(report.rotation_deg) > 5e-3)
    return max(0, reported - (after - before))


def soak_restarts(n: int, seed: int, time_scale: float) -> dict[str, float]:
    """Host sessions one after another against one firmware: every move made?"""
    from kvd.hardware.emulators import RobotEmulator
    from kvd.hardware.robot import RobotConfig, SerialRobot

    rng = np.random.default_rng(seed)
    fast = dict(reply_timeout_ms=80.0, done_margin_ms=300.0, poll_interval_ms=20.0)
    unexecuted = moves = 0
    worst = 0.0
    with RobotEmulator(time_scale=time_scale, seed=seed) as emu:
        for _ in range(n):
            robot = SerialRobot(RobotConfig(port=emu.port, **fast))
            robot.connect()
            sign = 1.0 if emu.position_mm < 100.0 else -1.0
            for _ in range(RESTART_MOVES):
                t_mm = sign * float(rng.uniform(0.1, 5.0))
                r_deg = float(rng.uniform(-30.0, 30.0))
                before = emu.executed
                report = robot.move(t_mm, r_deg)
                unexecuted += _made(before, emu.executed, report)
                moves += 1
            worst = max(worst, abs(robot.accumulated_translation_mm - emu.position_mm))
            robot.disconnect()
    return {
        "restart_sessions": n,
        "restart_moves": moves,
        "unexecuted_reported_restart": unexecuted,
        "restart_max_guard_odometry_mismatch_mm": worst,
    }


class _Recording:
    """Wraps the fake platform: the translation of every move begun after ``mark`` is set."""

    def __init__(self, platform) -> None:
        self.platform = platform
        self.mark_set = False
        self.after_mm = 0.0
        self.moves_after = 0
        self.pushes_after = 0
        original = platform.move

        def move(translation_mm: float, rotation_deg: float):
            late = self.mark_set
            report = original(translation_mm, rotation_deg)
            if late:
                self.moves_after += 1
                self.pushes_after += int(report.translation_mm > 0)
                self.after_mm += abs(report.translation_mm)
            return report

        platform.move = move


def _wait_for(predicate, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise RuntimeError(f"soak: timed out waiting for {predicate}")
        time.sleep(0.01)


def _session(out):
    from kvd.console import ChunkConfig, ConsoleConfig, ConsoleSession
    from kvd.envs.testing import FakePlatform

    platform = FakePlatform()
    recording = _Recording(platform)
    session = ConsoleSession(
        platform, out, config=ConsoleConfig(live_fps=0.0, view_width_px=160), demos=None
    )
    session.platform.config = ChunkConfig(chunk_mm=2.0, time_scale=0.0)
    return session, recording


def _insert(session, total_mm: float) -> None:
    from kvd.console import ChunkConfig

    session.platform.config = ChunkConfig(chunk_mm=2.0, time_scale=0.0)
    session.start_trial("manual", "LSA").result(timeout=30)
    for _ in range(round(total_mm / 5.0)):
        session.move(5.0, 0.0).result(timeout=10)
    session.stop()
    _wait_for(lambda: session.state()["busy"] is None and not session.interrupt.is_set())
    session.platform.config = ChunkConfig(chunk_mm=2.0, time_scale=1.0)  # the robot's pace


def _idle(session) -> None:
    _wait_for(lambda: not session._commands and session.state()["busy"] is None)
    time.sleep(0.3)  # anything still to run would start now
    _wait_for(lambda: not session._commands and session.state()["busy"] is None)


def _stop_during_retraction(out, stop_after_mm: float) -> float:
    """mm moved by platform moves begun after the STOP of a retraction."""
    session, rec = _session(out)
    try:
        _insert(session, 10.0)
        fut = session.retract()
        target = session.inner.accumulated_translation_mm - stop_after_mm
        _wait_for(lambda: session.inner.accumulated_translation_mm <= target)
        session.stop()
        rec.mark_set = True  # the chunk running now ends first; nothing may start after it
        fut.result(timeout=20)
        _idle(session)
        return rec.after_mm
    finally:
        session.close()


def _deadman_with_queue(out) -> int:
    """Pushes begun, and trials active, after a page that queued commands went away."""
    from fastapi.testclient import TestClient

    from kvd.console.app import create_app

    session, rec = _session(out)
    try:
        _insert(session, 10.0)
        token = "t" * 32
        client = TestClient(create_app(session, token, deadman_s=5.0))
        with client.websocket_connect(f"/ws/control?token={token}") as ws:
            ws.receive_json()
            ws.send_json({"type": "retract", "id": 1})
            ws.send_json({"type": "start", "mode": "manual", "target": "LSA", "id": 2})
            ws.send_json({"type": "move", "translation_mm": 3.0, "rotation_deg": 0.0, "id": 3})
            _wait_for(lambda: session.state()["busy"] == "retracting")
        rec.mark_set = True  # the page is gone
        _idle(session)
        return rec.pushes_after + int(bool(session.state()["trial"]["active"]))
    finally:
        session.close()


def soak_console_stops(n: int, seed: int, out) -> dict[str, float]:
    """STOP during a retraction, and a page that queues commands and leaves (dead-man)."""
    rng = np.random.default_rng(seed)
    moved_after_stop = sum(
        _stop_during_retraction(out / f"stop_{k}", float(rng.uniform(1.0, 8.0))) for k in range(n)
    )
    without_controller = sum(_deadman_with_queue(out / f"deadman_{k}") for k in range(n))
    return {
        "stop_retractions": n,
        "moved_after_stop_mm": moved_after_stop,
        "deadman_pages": n,
        "moves_without_controller": without_controller,
    }


def soak_console_links(n: int, time_scale: float) -> dict[str, float]:
    """An injected forged line before a real MOVE; keyless and silent peers before the client."""
    import socket
    import tempfile
    from pathlib import Path

    from kvd.hardware.auth import generate_key_file
    from kvd.hardware.console import ConsoleClient, ConsoleConfig
    from kvd.hardware.console_emulator import ConsoleEmulator
    from kvd.hardware.errors import HardwareError
    from kvd.hardware.faults import InjectingProxy

    unexecuted = failed = locked_out = 0
    worst = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        key = generate_key_file(Path(tmp) / "bench.key")
        for _ in range(n):
            with ConsoleEmulator(key_file=key, time_scale=time_scale) as emu:
                proxy = InjectingProxy(emu.port, inject_before=4)
                client = ConsoleClient(ConsoleConfig(port=proxy.port, key_file=str(key)))
                client.connect()
                for _ in range(3):
                    before = emu.executions
                    try:
                        report = client.move(1.0, 5.0)
                    except HardwareError:
                        failed += 1
                        continue
                    made = emu.executions - before
                    unexecuted += int(made == 0 and abs(report.translation_mm) > 5e-3)
                worst = max(worst, abs(client.accumulated_translation_mm - emu.position_mm))
                client.disconnect()
                proxy.close()
            with ConsoleEmulator(key_file=key, time_scale=time_scale) as emu:
                peers = []
                for _ in range(5):
                    s = socket.create_connection(("127.0.0.1", emu.port), timeout=2.0)
                    s.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n")
                    peers.append(s)
                peers.append(socket.create_connection(("127.0.0.1", emu.port)))  # silent
                _wait_for(lambda e=emu: e.denied_handshakes >= 5 or e.backoff_s > 0, 10.0)
                client = ConsoleClient(
                    ConsoleConfig(port=emu.port, key_file=str(key), reconnect_attempts=1)
                )
                try:
                    client.connect()
                    client.move(1.0, 0.0)
                except HardwareError:
                    locked_out += 1
                finally:
                    client.disconnect()
                    for s in peers:
                        s.close()
    return {
        "injected_line_trials": n,
        "unexecuted_reported_injected": unexecuted,
        "injected_moves_failed": failed,
        "injected_max_guard_odometry_mismatch_mm": worst,
        "lockout_trials": n,
        "locked_out_clients": locked_out,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--actions", type=int, default=100_000)
    parser.add_argument("--phantoms", type=int, default=100)
    parser.add_argument("--round-trips", type=int, default=10_000)
    parser.add_argument("--fault-rate", type=float, default=0.2, help="share of faulted trips")
    parser.add_argument("--time-scale", type=float, default=0.001, help="emulated motor speed-up")
    parser.add_argument("--scenarios", type=int, default=20, help="runs of each issue-33 case")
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
    robot_s = time.perf_counter() - t0 - sim_s
    import tempfile
    from pathlib import Path

    restarts = soak_restarts(args.scenarios, args.seed, args.time_scale)
    with tempfile.TemporaryDirectory() as tmp:
        stops = soak_console_stops(args.scenarios, args.seed, Path(tmp))
    links = soak_console_links(args.scenarios, args.time_scale)
    safety = {
        **restarts,
        **stops,
        **links,
        "unexecuted_reported": restarts["unexecuted_reported_restart"]
        + links["unexecuted_reported_injected"],
    }
    wall_s = time.perf_counter() - t0
    figures = {**sim, "sim_wall_s": sim_s, **robot, "robot_wall_s": robot_s, **safety}
    for key, value in {**figures, "wall_s": wall_s}.items():
        print(f"{key}: {value:.4f}" if isinstance(value, float) else f"{key}: {value}")


if __name__ == "__main__":
    main()
