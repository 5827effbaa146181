"""Screenshots of `kvd console` for the docs: manual mode and autonomous mode, on the sim.

    PYTHONPATH=src .venv/bin/python scripts/console_screenshots.py [--out docs/images]

The sim at 2448x2048 with FR-UNet and YOLOv8 (the console's defaults); the manual trial is
driven by key taps in headless Chromium (Debian's /usr/bin/chromium), chosen by the scripted
controller, toward the LSA and shot before it gets there; the autonomous one is the shipped
`kvd` policy on the LCA, paced at the robot's motor time, shot after a few steps.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

TOKEN = "screenshot-token"
ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("docs/images"))
    p.add_argument("--decisions", type=int, default=14, help="scripted moves before the shot")
    args = p.parse_args()

    import numpy as np
    from playwright.sync_api import sync_playwright

    from kvd.cli.demo import shipped_policy_path
    from kvd.console import ChunkConfig, ConsoleConfig, ConsoleSession, PolicyChoice
    from kvd.console.app import ServerThread, create_app
    from kvd.console.scripted import StopDriving, drive
    from kvd.envs import TARGETS
    from kvd.evaluation.rollout import load_policy
    from kvd.perception.segmentation.infer import DEFAULT_WEIGHTS
    from kvd.sim import SimPlatform

    choice = PolicyChoice("kvd", {t: shipped_policy_path(t, None, "kvd") for t in TARGETS})
    env_cfg = load_policy(choice.paths["LSA"]).config.env_config()
    sim = SimPlatform(camera=env_cfg.camera(2448, 2048), limits=env_cfg.limits)
    over = {"tip_source": "detector", "segmenter_weights": str(DEFAULT_WEIGHTS)}
    targets_px = {}
    for n, xyz in sim.phantom.targets_mm.items():
        u, v = sim.calibration.mm_to_px(np.asarray(xyz)[:2])
        targets_px[n] = (float(u), float(v))
    tmp = Path(tempfile.mkdtemp())
    session = ConsoleSession(
        sim,
        tmp / time.strftime("%Y%m%d-%H%M%S"),
        manual_env=env_cfg,
        env_overrides=lambda target, cfg: dict(over),
        policies=[choice],
        config=ConsoleConfig(chunk=ChunkConfig(time_scale=1.0)),
        info={"platform": "sim", "phantom": sim.phantom.name, "tip": "yolo"},
        targets_px=targets_px,
        limits=sim.limits,
    )
    args.out.mkdir(parents=True, exist_ok=True)
    try:
        with ServerThread(create_app(session, TOKEN)) as server, sync_playwright() as pw:
            ctx = pw.chromium.launch_persistent_context(
                str(tmp / "profile"),
                executable_path="/usr/bin/chromium",
                headless=True,
                args=ARGS,
                viewport={"width": 1440, "height": 900},
                bypass_csp=True,
            )
            page = ctx.new_page()
            page.goto(server.url(TOKEN))
            page.wait_for_function("window.kvd && window.kvd.frames > 0 && window.kvd.control")
            page.click("#start")
            page.wait_for_function(
                "window.kvd.state.trial && window.kvd.state.trial.active", timeout=300_000
            )
            session.platform.config = ChunkConfig(time_scale=0.0)  # the taps: no need to wait

            def tap(key: str) -> None:
                moves = page.evaluate("window.kvd.state.moves")
                page.keyboard.press(key)
                page.wait_for_function(f"window.kvd.state.moves > {moves}", timeout=60_000)

            step_mm = session.config.jog_translation_mm * session.config.default_speed
            step_deg = session.config.jog_rotation_deg * session.config.default_speed

            def send(t_mm: float, r_deg: float) -> dict:
                a0, t0 = session.platform.rotation_deg, sim.accumulated_translation_mm
                for key, n in (
                    ("a" if r_deg > 0 else "d", round(abs(r_deg) / step_deg)),
                    ("w" if t_mm > 0 else "s", max(1, round(abs(t_mm) / step_mm))),
                ):
                    for _ in range(n):
                        tap(key)
                return {
                    "translation_mm": sim.accumulated_translation_mm - t0,
                    "rotation_deg": session.platform.rotation_deg - a0,
                }

            def on_step(step: int, report: object, dist: float) -> None:
                if step + 1 >= args.decisions:
                    raise StopDriving

            drive(sim, "LSA", send, on_step=on_step)
            time.sleep(1.0)
            page.screenshot(path=str(args.out / "console_manual.png"))
            page.click("#stop")
            page.wait_for_function("!window.kvd.state.trial.active", timeout=60_000)
            session.platform.config = ChunkConfig(time_scale=1.0)
            page.select_option("#mode", "autonomous")
            page.select_option("#policy", "kvd")
            page.select_option("#target", "LCA")
            page.click("#start")
            page.wait_for_function(
                "window.kvd.state.trial && window.kvd.state.trial.number === 2 && "
                "window.kvd.state.trial.steps >= 9",
                timeout=300_000,
            )
            time.sleep(0.5)
            page.screenshot(path=str(args.out / "console_autonomous.png"))
            page.click("#stop")
            page.wait_for_function("!window.kvd.state.trial.active", timeout=60_000)
            ctx.close()
    finally:
        session.close()
    print(f"wrote {args.out / 'console_manual.png'} and {args.out / 'console_autonomous.png'}")


if __name__ == "__main__":
    main()
