"""The console in a real browser: Playwright driving Debian's headless Chromium.

Opens the page, sees the live frame change after key presses, drives the simulated wire into
the LSA with the keyboard (key taps chosen by the scripted controller from the sim's ground
truth, so the test does not depend on one trajectory of the physics), presses STOP, and
checks the saved trial and its Minari episode.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
TOKEN = "browser-test-token"
# One tap at the page's default speed (50 %) of these full-speed increments: 2 mm, 15 deg.
JOG_MM, JOG_DEG = 4.0, 30.0

if not CHROMIUM.is_file():
    pytest.skip(
        f"Debian's chromium is not installed at {CHROMIUM} (apt-get install chromium)",
        allow_module_level=True,
    )
sync_api = pytest.importorskip("playwright.sync_api", reason="playwright (python) not installed")
pytest.importorskip("minari")


@pytest.fixture
def sim_session(tmp_path):
    from kvd.console import ConsoleConfig, ConsoleSession
    from kvd.console.demos import DemonstrationWriter
    from kvd.sim import CameraConfig, SimPlatform

    sim = SimPlatform(camera=CameraConfig(width_px=612, height_px=512))
    out = tmp_path / "session"
    s = ConsoleSession(
        sim,
        out,
        config=ConsoleConfig(
            live_fps=0.0, view_width_px=612, jog_translation_mm=JOG_MM, jog_rotation_deg=JOG_DEG
        ),
        demos=DemonstrationWriter(out / "minari", "browser"),
        info={"platform": "sim", "phantom": sim.phantom.name},
    )
    yield s
    s.close()


@pytest.fixture
def page(sim_session, tmp_path):
    from kvd.console.app import ServerThread, create_app

    with ServerThread(create_app(sim_session, TOKEN)) as server:
        with sync_api.sync_playwright() as p:
            context = p.chromium.launch_persistent_context(
                str(tmp_path / "chromium-profile"),
                executable_path=str(CHROMIUM),
                headless=True,
                args=CHROMIUM_ARGS,
                viewport={"width": 1280, "height": 860},
                bypass_csp=True,  # Playwright's wait_for_function evaluates strings
            )
            pg = context.new_page()
            pg.goto(server.url(TOKEN))
            pg.wait_for_function("window.kvd && window.kvd.frames > 0 && window.kvd.control")
            yield pg
            context.close()


def _tap(page, key: str) -> None:
    moves = page.evaluate("window.kvd.state.moves")
    page.keyboard.press(key)
    page.wait_for_function(f"window.kvd.state.moves > {moves}", timeout=10_000)


def test_drive_into_a_branch_with_the_keyboard_then_stop(page, sim_session):
    import minari

    from kvd.console.scripted import StopDriving, drive
    from kvd.phantom.navigation import vessel_at

    session = sim_session
    sim = session.inner
    shot = page.locator("#frame")
    idle = shot.screenshot()
    frames = page.evaluate("window.kvd.frames")
    time.sleep(0.3)
    assert page.evaluate("window.kvd.frames") == frames  # nothing moves, no new frame
    page.click("#start")
    page.wait_for_function("window.kvd.state.trial && window.kvd.state.trial.active")
    page.wait_for_function(f"window.kvd.frames > {frames}")
    before = shot.screenshot()
    frames = page.evaluate("window.kvd.frames")
    for _ in range(3):
        _tap(page, "w")
    page.wait_for_function(f"window.kvd.frames > {frames}")
    assert shot.screenshot() != before != idle
    assert session.inner.accumulated_translation_mm == pytest.approx(6.0, abs=1e-6)

    taps = {"n": 0}

    def send(t_mm: float, r_deg: float) -> dict:
        """One decision of the scripted controller as key taps (rotation first)."""
        step_mm, step_deg = JOG_MM * 0.5, JOG_DEG * 0.5
        n_r, n_t = round(abs(r_deg) / step_deg), round(abs(t_mm) / step_mm)
        if n_r == n_t == 0:
            n_t, n_r = (1, 0) if abs(t_mm) / step_mm >= abs(r_deg) / step_deg else (0, 1)
        a0, t0 = session.platform.rotation_deg, sim.accumulated_translation_mm
        for key, n in (("a" if r_deg > 0 else "d", n_r), ("w" if t_mm > 0 else "s", n_t)):
            for _ in range(n):
                _tap(page, key)
                taps["n"] += 1
        last = session.state()["last_step"] or {}
        return {
            "translation_mm": sim.accumulated_translation_mm - t0,
            "rotation_deg": session.platform.rotation_deg - a0,
            "stalled": bool(last.get("stalled")),
        }

    def on_step(step, report, distance_mm):
        in_branch = vessel_at(sim.phantom, sim.ground_truth().tip_mm) == "LSA"
        if in_branch or not session.state()["trial"]["active"] or taps["n"] > 400:
            raise StopDriving

    drive(sim, "LSA", send, on_step=on_step)
    assert vessel_at(sim.phantom, sim.ground_truth().tip_mm) == "LSA"
    assert session.platform.rotation_deg != 0.0  # the rotation keys turned the wire
    page.click("#stop")
    page.wait_for_function("window.kvd.state.trial && !window.kvd.state.trial.active")
    state = page.evaluate("window.kvd.state")
    steps = 3 + taps["n"]
    assert state["trial"]["steps"] == steps
    assert state["trial"]["end_reason"] in ("stopped: STOP", "reached the target")
    assert len(page.evaluate("window.kvd.latencies")) >= steps - 1

    trial = json.loads((session.out_dir / "trials" / "trial_0001.json").read_text())
    assert trial["meta"]["trial"]["mode"] == "manual"
    assert trial["summary"]["steps"] == steps
    assert {s["actor"] for s in trial["steps"]} == {"operator"}
    os.environ["MINARI_DATASETS_PATH"] = str(session.out_dir / "minari")
    try:
        dataset = minari.load_dataset(trial["meta"]["trial"]["minari"]["dataset_id"])
        (episode,) = list(dataset.iterate_episodes())
    finally:
        del os.environ["MINARI_DATASETS_PATH"]
    assert len(episode.actions) == steps and len(episode.observations) == steps + 1
