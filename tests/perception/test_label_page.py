"""The labelling page in a real browser: paint, click the tip, save (slow: starts chromium)."""

from __future__ import annotations

import shutil
import socket
import threading
import time

import cv2
import numpy as np
import pytest

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"


@pytest.mark.slow
def test_paint_click_and_save_in_a_browser(tmp_path):
    pytest.importorskip("fastapi")
    uvicorn = pytest.importorskip("uvicorn")
    playwright = pytest.importorskip("playwright.sync_api")
    if not shutil.which(CHROMIUM):
        pytest.skip("no chromium")
    from kvd.perception.label_app import LabelAppConfig, create_app
    from kvd.perception.labels import load_masks, load_tips

    cv2.imwrite(str(tmp_path / "a.png"), np.full((200, 300), 180, np.uint8))

    class Empty:
        def segment(self, frame):
            return np.zeros(frame.shape, bool)

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = uvicorn.Server(
        uvicorn.Config(
            create_app(LabelAppConfig(tmp_path, mm_per_px=0.1), Empty()),
            host="127.0.0.1",
            port=port,
            log_level="warning",
        )
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    try:
        for _ in range(100):
            if server.started:
                break
            time.sleep(0.05)
        with playwright.sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
            page = browser.new_page(viewport={"width": 800, "height": 600})
            page.goto(f"http://127.0.0.1:{port}/")
            page.wait_for_function("document.getElementById('info').textContent.includes('a.png')")
            box = page.locator("#tip").bounding_box()
            page.mouse.move(box["x"] + 100, box["y"] + 100)
            page.mouse.down()
            page.mouse.move(box["x"] + 150, box["y"] + 100, steps=10)
            page.mouse.up()
            page.keyboard.press("t")
            page.mouse.click(box["x"] + 150, box["y"] + 100)
            page.keyboard.press("s")
            page.wait_for_function(
                "document.getElementById('info').textContent.includes('tip saved')"
            )
            browser.close()
    finally:
        server.should_exit = True
        thread.join(timeout=5)
    (item,) = load_masks(tmp_path, tmp_path / "masks").items
    assert item.mask[100, 100] and item.mask[100, 150] and not item.mask[20, 20]
    (tip,) = load_tips(tmp_path, tmp_path / "labels").items
    np.testing.assert_allclose(tip.tip_px, [150, 100], atol=2)
