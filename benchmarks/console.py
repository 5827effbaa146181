"""The operator console on the sim: live-view frame rate, key-press-to-move latency, and the
paper's efficiency comparison (MSC vs KVD) from trials driven through the console's API.

    python -m benchmarks.console                          # all three parts, 5 trials per target
    python -m benchmarks.console --trials 1 --targets LSA  # a quick run
    python -m benchmarks.console --skip-trials            # frame rate and latency only

Everything goes through the running console (in this process, served on 127.0.0.1 and used
over its WebSockets like the page does):

- frame rate: JPEG frames received by a watcher of ``/ws/view``, idle (the live capture as
  fast as it goes, and at the default 10 frames/s cap) and while an increment is held;
- latency: key taps in headless Chromium (Playwright, Debian's ``/usr/bin/chromium``) until
  the page gets the state that reports the move executed (``window.kvd.latencies``); without
  chromium, the same over the control WebSocket (``latency_source`` says which);
- trials: for each target, ``--trials`` manual trials driven by the scripted controller
  (:mod:`kvd.console.scripted`, ground truth standing in for the operator's eyes) through the
  control link's ``move`` command, and as many autonomous trials with the shipped policies;
  then ``kvd table --trials`` on the session (efficiency.md / .png / .json).

Prints ``key: value`` lines. The machine is shared: quote medians and ratios.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import statistics
import threading
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

TOKEN = "benchmark-token"
CHROMIUM = Path("/usr/bin/chromium")


class ControlClient:
    """The control link as a script uses it: commands with replies, and a heartbeat."""

    def __init__(self, url: str) -> None:
        from websockets.sync.client import connect

        self._stack = contextlib.ExitStack()
        self.ws = self._stack.enter_context(connect(url, max_size=None))
        hello = json.loads(self.ws.recv())
        if not hello.get("granted"):
            raise RuntimeError(f"no control: {hello}")
        self._id = 0
        self._alive = True
        self._beat = threading.Thread(target=self._heartbeat, daemon=True)
        self._beat.start()

    def _heartbeat(self) -> None:
        while self._alive:
            try:
                self.ws.send(json.dumps({"type": "heartbeat"}))
            except Exception:
                return
            time.sleep(0.4)

    def send(self, msg: dict[str, Any]) -> None:
        self.ws.send(json.dumps(msg))

    def call(self, msg: dict[str, Any], timeout_s: float = 600.0) -> dict[str, Any]:
        self._id += 1
        ref = self._id
        self.send({**msg, "id": ref})
        deadline = time.monotonic() + timeout_s
        while True:
            m = json.loads(self.ws.recv(timeout=max(deadline - time.monotonic(), 0.01)))
            if m.get("type") == "result" and m.get("id") == ref:
                return m

    def close(self) -> None:
        self._alive = False
        self._stack.close()


def _view_url(port: int, path: str) -> str:
    return f"ws://127.0.0.1:{port}{path}?token={TOKEN}"


def count_frames(port: int, seconds: float) -> tuple[float, int]:
    """Frames per second a watcher receives over ``seconds``."""
    from websockets.sync.client import connect

    with connect(_view_url(port, "/ws/view"), max_size=None) as ws:
        t0 = time.perf_counter()
        n = 0
        while (now := time.perf_counter()) - t0 < seconds:
            try:
                m = ws.recv(timeout=max(seconds - (now - t0), 0.01))
            except TimeoutError:
                break
            if isinstance(m, bytes):
                n += 1
        return n / (time.perf_counter() - t0), n


def _median(values: list[float]) -> float:
    return statistics.median(values) if values else float("nan")


def _p90(values: list[float]) -> float:
    return sorted(values)[int(0.9 * (len(values) - 1))] if values else float("nan")


def frame_rate(session: Any, port: int, seconds: float) -> dict[str, float]:
    from kvd.console.view import encode_jpeg, render_view

    cfg = session.config
    out: dict[str, float] = {}
    for key, fps in (("view_fps_idle_uncapped", 100.0), ("view_fps_idle_default_cap", 10.0)):
        session.config = dataclasses.replace(cfg, live_fps=fps)
        out[key], _ = count_frames(port, seconds)
    # Where a frame's time goes (the worker's capture; each watcher's overlays + JPEG).
    caps, draws = [], []
    for _ in range(10):
        t0 = time.perf_counter()
        session.inner.capture()
        caps.append(1000 * (time.perf_counter() - t0))
        v = session.latest_view()
        t0 = time.perf_counter()
        encode_jpeg(render_view(v, cfg.view_width_px, frozenset({"tip", "path", "target"})))
        draws.append(1000 * (time.perf_counter() - t0))
    out["capture_ms"] = _median(caps)
    out["overlay_jpeg_ms"] = _median(draws)
    # Moving: a held push (increments back to back, each an env step with tip detection).
    session.config = dataclasses.replace(cfg, live_fps=10.0)
    ctl = ControlClient(_view_url(port, "/ws/control"))
    try:
        r = ctl.call({"type": "start", "mode": "manual", "target": "LSA"})
        if not r["ok"]:
            raise RuntimeError(r)
        moves0 = session.state()["moves"]
        stop = threading.Event()

        def hold() -> None:
            while not stop.is_set():
                ctl.send({"type": "jog", "push": 1.0, "rotate": 0.0, "speed": 0.25, "press": 1})
                time.sleep(0.1)

        holder = threading.Thread(target=hold, daemon=True)
        holder.start()
        t0 = time.perf_counter()
        out["view_fps_moving"], _ = count_frames(port, seconds)
        out["increments_per_s_moving"] = (session.state()["moves"] - moves0) / (
            time.perf_counter() - t0
        )
        stop.set()
        holder.join()
        ctl.send({"type": "jog", "push": 0.0, "rotate": 0.0, "speed": 0.25, "press": 1})
        ctl.send({"type": "stop"})
        time.sleep(0.5)
    finally:
        ctl.close()
        session.config = cfg
    return out


def latency_browser(url: str, taps: int, profile: Path) -> list[float]:
    """Key taps in headless Chromium; ms from keydown to the state reporting the move done."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            str(profile),
            executable_path=str(CHROMIUM),
            headless=True,
            args=[
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-quic",
                "--no-first-run",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
            ],
            bypass_csp=True,
        )
        page = ctx.new_page()
        page.goto(url)
        page.wait_for_function("window.kvd && window.kvd.frames > 0 && window.kvd.control")
        page.click("#start")
        page.wait_for_function(
            "window.kvd.state.trial && window.kvd.state.trial.active", timeout=300_000
        )
        for i in range(taps):
            n = page.evaluate("window.kvd.latencies.length")
            page.keyboard.press("w" if i % 4 else "a")
            page.wait_for_function(f"window.kvd.latencies.length > {n}", timeout=60_000)
            time.sleep(0.2)
        lat = list(page.evaluate("window.kvd.latencies"))
        page.click("#stop")
        page.wait_for_function("!window.kvd.state.trial.active", timeout=60_000)
        ctx.close()
    return lat


def latency_ws(port: int, session: Any, taps: int) -> list[float]:
    """The same over the control WebSocket: jog press -> the state reporting it executed."""
    from websockets.sync.client import connect

    ctl = ControlClient(_view_url(port, "/ws/control"))
    lat = []
    try:
        ctl.call({"type": "start", "mode": "manual", "target": "LSA"})
        with connect(_view_url(port, "/ws/view"), max_size=None) as view:
            for press in range(1, taps + 1):
                t0 = time.perf_counter()
                ctl.send({"type": "jog", "push": 1.0, "rotate": 0.0, "speed": 0.25, "press": press})
                ctl.send({"type": "jog", "push": 0.0, "rotate": 0.0, "speed": 0.25, "press": press})
                while True:
                    m = view.recv(timeout=60)
                    if isinstance(m, str) and json.loads(m).get("last_press") == press:
                        lat.append(1000 * (time.perf_counter() - t0))
                        break
                time.sleep(0.2)
        ctl.send({"type": "stop"})
        time.sleep(0.5)
    finally:
        ctl.close()
    return lat


def trials(session: Any, port: int, targets: list[str], n: int, policy: str) -> None:
    """``n`` MSC trials (scripted controller through the control link) and ``n`` KVD trials
    per target."""
    from kvd.console.scripted import StopDriving, drive

    ctl = ControlClient(_view_url(port, "/ws/control"))
    sim = session.inner
    try:
        for target in targets:
            for _ in range(n):
                r = ctl.call({"type": "start", "mode": "manual", "target": target})
                if not r["ok"]:
                    raise RuntimeError(r["error"])

                def send(t_mm: float, r_deg: float) -> dict[str, Any]:
                    res = ctl.call({"type": "move", "translation_mm": t_mm, "rotation_deg": r_deg})
                    if not res["ok"]:
                        raise StopDriving  # the trial ended (target reached)
                    return res["result"]

                def on_step(step: int, report: Any, dist: float) -> None:
                    if not session.state()["trial"]["active"]:
                        raise StopDriving

                _, moves = drive(sim, target, send, on_step=on_step)
                if session.state()["trial"]["active"]:
                    ctl.send({"type": "stop"})
                _wait_idle(session)
                _report_trial(session)
                r = ctl.call(
                    {"type": "start", "mode": "autonomous", "target": target, "policy": policy}
                )
                if not r["ok"]:
                    raise RuntimeError(r["error"])
                _wait_idle(session)
                _report_trial(session)
    finally:
        ctl.close()


def _wait_idle(session: Any, timeout_s: float = 1800.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        s = session.state()
        if s["trial"] and not s["trial"]["active"] and not s["busy"]:
            return
        time.sleep(0.05)
    raise TimeoutError("the trial did not end")


def _report_trial(session: Any) -> None:
    t = session.state()["trial"]
    r = session.state()["readouts"]
    print(
        f"trial {t['number']}: {t['mode']} {t['target']}: "
        f"{'reached' if t['reached'] else 'NOT reached'} ({t['end_reason']}) in {t['steps']} "
        f"steps, wall {r['elapsed_s']:.1f} s, motor {r['motor_s']:.1f} s",
        flush=True,
    )


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--targets", nargs="+", default=["LSA", "LCA", "BCA"])
    p.add_argument("--trials", type=int, default=5, help="per target and method (paper: 5)")
    p.add_argument("--policies", default="kvd", choices=("kvd", "state"), help="shipped set")
    p.add_argument("--tip", choices=("yolo", "oracle"), default="yolo")
    p.add_argument("--segmenter", choices=("frunet", "oracle"), default="frunet")
    p.add_argument("--width-px", type=int, default=2448)
    p.add_argument("--height-px", type=int, default=2048)
    p.add_argument(
        "--time-scale",
        type=float,
        default=0.0,
        help="sim pacing of the trials (0: unpaced; the table adds the motor time)",
    )
    p.add_argument("--seconds", type=float, default=5.0, help="frame-rate windows")
    p.add_argument("--taps", type=int, default=20, help="latency key taps")
    p.add_argument("--out", type=Path, default=Path("kvd_out/benchmarks/console"))
    p.add_argument("--skip-fps", action="store_true")
    p.add_argument("--skip-latency", action="store_true")
    p.add_argument("--skip-trials", action="store_true")
    args = p.parse_args(argv)

    import numpy as np

    from kvd.agents.loading import load_policy
    from kvd.cli.demo import shipped_policy_path
    from kvd.config import RandomizationConfig
    from kvd.console import ChunkConfig, ConsoleConfig, ConsoleSession, PolicyChoice
    from kvd.console.app import ServerThread, create_app
    from kvd.console.demos import DemonstrationWriter
    from kvd.console.trials import comparison, find_trials, write_comparison
    from kvd.constants import TARGETS
    from kvd.envs import sim_camera
    from kvd.sim import SimPlatform

    choice = PolicyChoice(
        args.policies, {t: shipped_policy_path(t, None, args.policies) for t in TARGETS}
    )
    env_cfg = load_policy(choice.paths["LSA"]).config.env.replace(
        phantoms={"seeds": None, "pool": None}, randomization=RandomizationConfig()
    )  # test mode, as kvd console's manual trials
    overrides: dict[str, Any] = {
        "tip_source": "detector" if args.tip == "yolo" else "oracle",
        "segmenter_weights": None,
    }
    if args.segmenter == "frunet":
        from kvd.perception.segmentation.infer import DEFAULT_WEIGHTS

        overrides["segmenter_weights"] = str(DEFAULT_WEIGHTS)
    t0 = time.perf_counter()
    sim = SimPlatform(
        camera=sim_camera(env_cfg, args.width_px, args.height_px), limits=env_cfg.task.limits
    )
    targets_px = {
        n: tuple(float(v) for v in sim.calibration.mm_to_px(np.asarray(xyz)[:2]))
        for n, xyz in sim.phantom.targets_mm.items()
    }
    stamp = time.strftime("%Y%m%d-%H%M%S")
    print(f"frame_px: {args.width_px}x{args.height_px}")
    print(f"tip: {args.tip}")
    print(f"segmenter: {args.segmenter}")

    def make_session(folder: Path, time_scale: float) -> Any:
        return ConsoleSession(
            sim,
            folder,
            manual_env=env_cfg,
            env_overrides=lambda target, cfg: dict(overrides),
            policies=[choice],
            config=ConsoleConfig(
                live_fps=10.0,
                chunk=ChunkConfig(chunk_mm=2.0, chunk_deg=10.0, time_scale=time_scale),
            ),
            demos=DemonstrationWriter(folder / "minari", folder.name),
            info={"platform": "sim", "phantom": sim.phantom.name, "tip": args.tip},
            targets_px=targets_px,
            limits=sim.limits,
        )

    if not (args.skip_fps and args.skip_latency):
        session = make_session(args.out / f"{stamp}-view", 0.0)
        print(f"setup_s: {time.perf_counter() - t0:.1f}")
        try:
            with ServerThread(create_app(session, TOKEN)) as server:
                if not args.skip_fps:
                    for k, v in frame_rate(session, server.port, args.seconds).items():
                        print(f"{k}: {v:.1f}", flush=True)
                if not args.skip_latency:
                    if CHROMIUM.is_file():
                        lat = latency_browser(server.url(TOKEN), args.taps, args.out / "chromium")
                        source = "chromium key taps (Playwright)"
                    else:
                        lat = latency_ws(server.port, session, args.taps)
                        source = "control WebSocket (no chromium)"
                    print(f"latency_source: {source}")
                    print(f"key_to_move_ms_median: {_median(lat):.0f}")
                    print(f"key_to_move_ms_p90: {_p90(lat):.0f}")
                    print(f"key_to_move_n: {len(lat)}", flush=True)
        finally:
            session.close()
    if args.skip_trials:
        return
    session_dir = args.out / f"{stamp}-trials"
    session = make_session(session_dir, args.time_scale)
    session.config = dataclasses.replace(session.config, live_fps=0.0)
    print(f"session: {session_dir}")
    t1 = time.perf_counter()
    try:
        with ServerThread(create_app(session, TOKEN)) as server:
            trials(session, server.port, args.targets, args.trials, args.policies)
    finally:
        session.close()
    print(f"trials_wall_s: {time.perf_counter() - t1:.0f}")
    files = write_comparison([session_dir])
    for row in comparison(find_trials([session_dir])):
        key = f"{row['method'].replace(' ', '_').replace(',', '')}_{row['target']}"
        w = row["procedure_time_s"]
        print(f"{key}_reached: {row['n_reached']}/{row['n_trials']}")
        print(f"{key}_procedure_time_s: {w['mean']:.1f} +- {w['std']:.1f}")
        print(f"{key}_motor_time_s: {row['motor_time_s']['mean']:.1f}")
        print(f"{key}_wall_time_s: {row['wall_time_s']['mean']:.1f}")
    print("wrote: " + ", ".join(str(f) for f in files))


if __name__ == "__main__":
    main()
