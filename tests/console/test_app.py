"""The console's web API with FastAPI's test client over the fake platform: token, one
controller, refused moves, STOP, the dead-man on a dropped or silent control link."""

from __future__ import annotations

import json
import time

import pytest
from starlette.websockets import WebSocketDisconnect

from kvd.console import ConsoleError
from tests.console.conftest import wait_for

pytest.importorskip("fastapi")
from fastapi.testclient import TestClient  # noqa: E402

from kvd.console.app import CLOSE_DEADMAN, CLOSE_TAKEN, create_app  # noqa: E402

TOKEN = "test-token-123"


@pytest.fixture
def session(make_session):
    return make_session()


@pytest.fixture
def client(session):
    return TestClient(create_app(session, TOKEN, deadman_s=5.0))


def _result(ws, ref):
    """The ``result`` message of command ``ref`` (skipping others)."""
    while True:
        m = ws.receive_json()
        if m.get("type") == "result" and m.get("id") == ref:
            return m


def _start_manual(ws, target="LSA", ref=1):
    ws.send_json({"type": "start", "mode": "manual", "target": target, "id": ref})
    r = _result(ws, ref)
    assert r["ok"], r
    return r


def test_every_request_needs_the_token(client):
    assert client.get("/").status_code == 403
    assert client.get("/?token=wrong").status_code == 403
    assert client.get("/api/state").status_code == 403
    assert client.get("/static/console.js").status_code == 403
    page = client.get(f"/?token={TOKEN}")
    assert page.status_code == 200 and "STOP" in page.text
    # the page's own requests carry it as a cookie (the TestClient's server port is 80)
    assert page.cookies.get("kvd_console_token_80") == TOKEN
    assert client.get("/static/console.js").status_code == 200
    fresh = TestClient(client.app)
    assert fresh.get("/api/state", headers={"Authorization": f"token {TOKEN}"}).status_code == 200
    for path in ("/ws/view", "/ws/control"):
        with pytest.raises(WebSocketDisconnect):
            with fresh.websocket_connect(path) as ws:
                ws.receive_text()
        with pytest.raises(WebSocketDisconnect):
            with fresh.websocket_connect(f"{path}?token=wrong") as ws:
                ws.receive_text()


def test_the_cookie_is_the_ports_own_and_the_token_does_not_leak(client):
    page = client.get(f"/?token={TOKEN}")
    # Two consoles on one host (ports 8900, 8901) must not overwrite each other's cookie.
    assert [c.name for c in page.cookies.jar] == ["kvd_console_token_80"]
    for response in (page, client.get("/static/console.js"), client.get("/api/state")):
        assert response.headers["Referrer-Policy"] == "no-referrer"
        csp = response.headers["Content-Security-Policy"]
        assert "connect-src 'self'" in csp and "ws:" not in csp  # no socket to other hosts
    assert "history.replaceState" in client.get("/static/console.js").text
    assert client.get("/api/state").status_code == 200  # by the cookie alone


def test_a_foreign_origin_cannot_open_the_control_link(client):
    headers = {"origin": "http://evil.example"}
    with pytest.raises(WebSocketDisconnect):
        with client.websocket_connect(f"/ws/control?token={TOKEN}", headers=headers) as ws:
            ws.receive_text()


def test_one_controller_at_a_time_others_watch(client):
    with client.websocket_connect(f"/ws/control?token={TOKEN}") as first:
        assert first.receive_json() == {"type": "control", "granted": True}
        with client.websocket_connect(f"/ws/control?token={TOKEN}") as second:
            m = second.receive_json()
            assert m["type"] == "control" and m["granted"] is False
            with pytest.raises(WebSocketDisconnect) as exc:
                second.receive_json()
            assert exc.value.code == CLOSE_TAKEN
        with client.websocket_connect(f"/ws/view?token={TOKEN}") as watcher:
            state = json.loads(watcher.receive_text())
            assert state["type"] == "state" and state["controlled"] is True
            frame = watcher.receive_bytes()
            assert frame[:2] == b"\xff\xd8"  # a JPEG
        _start_manual(first)
    # The first controller left: the next page gets control.
    with client.websocket_connect(f"/ws/control?token={TOKEN}") as third:
        assert third.receive_json()["granted"] is True


def test_a_refused_move_is_reported_and_nothing_moves(client, session):
    with client.websocket_connect(f"/ws/control?token={TOKEN}") as ws:
        ws.receive_json()
        _start_manual(ws)
        ws.send_json({"type": "move", "translation_mm": -15.0, "rotation_deg": 0.0, "id": 2})
        ok = _result(ws, 2)
        assert ok["ok"] and not ok["result"]["refused"]
        before = session.inner.accumulated_translation_mm
        steps = session.state()["trial"]["steps"]
        # d_b is 20 mm: another 15 mm back would leave the movement range.
        ws.send_json({"type": "move", "translation_mm": -15.0, "rotation_deg": 0.0, "id": 3})
        refused = _result(ws, 3)
        assert refused["ok"] and refused["result"]["refused"]
        assert "range" in refused["result"]["message"]  # the platform guard's own words
        assert session.inner.accumulated_translation_mm == before
        state = session.state()
        assert state["trial"]["steps"] == steps and state["trial"]["active"]
        assert any(e["level"] == "refused" for e in state["events"])
        # Beyond the per-step limit S: refused before the platform sees it.
        ws.send_json({"type": "move", "translation_mm": 25.0, "rotation_deg": 0.0, "id": 4})
        too_big = _result(ws, 4)
        assert not too_big["ok"] and "per-step limits" in too_big["error"]


def test_stop_ends_held_input_and_the_trial(client, session):
    with client.websocket_connect(f"/ws/control?token={TOKEN}") as ws:
        ws.receive_json()
        _start_manual(ws)
        ws.send_json({"type": "jog", "push": 1.0, "rotate": 0.0, "speed": 0.5, "press": 1})
        wait_for(lambda: session.state()["moves"] >= 1, what="the first increment")
        ws.send_json({"type": "stop"})
        state = wait_for(
            lambda: (s := session.state())["trial"]["active"] is False and s, what="trial end"
        )
        assert state["trial"]["end_reason"] == "stopped: STOP"
        moves = state["moves"]
        # Held input was dropped: a refresh of the same press moves nothing more.
        ws.send_json({"type": "jog", "push": 1.0, "rotate": 0.0, "speed": 0.5, "press": 1})
        ws.send_json({"type": "heartbeat"})
        assert session.state()["moves"] == moves
    saved = json.loads((session.out_dir / "trials" / "trial_0001.json").read_text())
    assert saved["meta"]["trial"]["mode"] == "manual"
    assert saved["meta"]["trial"]["end_reason"] == "stopped: STOP"
    assert len(saved["steps"]) == saved["summary"]["steps"] >= 1


def test_a_dropped_control_link_stops_the_robot(client, session):
    with client.websocket_connect(f"/ws/control?token={TOKEN}") as ws:
        ws.receive_json()
        _start_manual(ws)
        ws.send_json({"type": "jog", "push": 1.0, "rotate": 0.0, "speed": 0.3, "press": 1})
        wait_for(lambda: session.state()["moves"] >= 1, what="moving")
    state = wait_for(
        lambda: (s := session.state())["trial"]["active"] is False and s, what="stop on drop"
    )
    assert state["trial"]["end_reason"] == "stopped: control connection lost"
    moves = state["moves"]
    assert wait_for(lambda: session.state()["moves"] == moves)


def test_a_silent_control_link_trips_the_dead_man(session):
    client = TestClient(create_app(session, TOKEN, deadman_s=0.3))
    with client.websocket_connect(f"/ws/control?token={TOKEN}") as ws:
        ws.receive_json()
        _start_manual(ws)
        with pytest.raises(WebSocketDisconnect) as exc:
            while True:
                ws.receive_json()  # the page sends nothing: no heartbeat
        assert exc.value.code == CLOSE_DEADMAN
    state = wait_for(lambda: (s := session.state())["trial"]["active"] is False and s)
    assert "dead-man" in state["trial"]["end_reason"]


def test_any_watcher_may_stop(client, session):
    with client.websocket_connect(f"/ws/control?token={TOKEN}") as ws:
        ws.receive_json()
        _start_manual(ws)
        with client.websocket_connect(f"/ws/view?token={TOKEN}") as watcher:
            watcher.send_text(json.dumps({"type": "stop"}))
            state = wait_for(lambda: (s := session.state())["trial"]["active"] is False and s)
        assert state["trial"]["end_reason"].startswith("stopped: STOP (watcher)")


def test_a_watcher_choosing_overlays_gets_a_new_frame(client):
    with client.websocket_connect(f"/ws/view?token={TOKEN}") as watcher:
        assert json.loads(watcher.receive_text())["type"] == "state"
        first = watcher.receive_bytes()
        watcher.send_text(json.dumps({"type": "overlays", "on": []}))
        m = watcher.receive()
        while "bytes" not in m or m["bytes"] is None:
            m = watcher.receive()
        assert m["bytes"][:2] == b"\xff\xd8" and first[:2] == b"\xff\xd8"


def test_a_page_that_queues_commands_and_leaves_moves_nothing(session):
    from kvd.console import ChunkConfig

    # The wire 10 mm in, then a retraction paced like the robot (~0.6 s): the page's start
    # and move wait behind it in the queue when the page goes.
    session.start_trial("manual", "LSA").result(timeout=30)
    session.move(10.0, 0.0).result(timeout=10)
    session.stop()
    wait_for(lambda: not session.state()["trial"]["active"] and not session.interrupt.is_set())
    session.platform.config = ChunkConfig(chunk_mm=2.0, time_scale=1.0)
    client = TestClient(create_app(session, TOKEN, deadman_s=5.0))
    with client.websocket_connect(f"/ws/control?token={TOKEN}") as ws:
        ws.receive_json()
        ws.send_json({"type": "retract", "id": 1})
        ws.send_json({"type": "start", "mode": "manual", "target": "LSA", "id": 2})
        ws.send_json({"type": "move", "translation_mm": 3.0, "rotation_deg": 0.0, "id": 3})
        wait_for(lambda: session.state()["busy"] == "retracting", what="the retraction")
    wait_for(lambda: not session._commands and session.state()["busy"] is None)
    time.sleep(0.3)  # a command still to run would start now
    state = session.state()
    assert state["trials_done"] == 1 and not state["trial"]["active"]  # no trial without a page
    inserted = session.inner.accumulated_translation_mm
    assert 0.0 < inserted < 10.0  # the retraction stopped with the link; nothing pushed
    # With no page in control, the session refuses to start or move.
    assert not state["controlled"]
    with pytest.raises(ConsoleError, match="no page controls"):
        session.start_trial("manual", "LSA")
    with pytest.raises(ConsoleError, match="no page controls"):
        session.move(1.0, 0.0)
    assert session.inner.accumulated_translation_mm == inserted


def test_commands_run_only_for_the_controlling_link(session):
    client = TestClient(create_app(session, TOKEN, deadman_s=5.0))
    with client.websocket_connect(f"/ws/control?token={TOKEN}") as ws:
        ws.receive_json()
        with pytest.raises(ConsoleError, match="does not come from the controlling page"):
            session.start_trial("manual", "LSA")  # a caller without the link
        _start_manual(ws)
        ws.send_json({"type": "move", "translation_mm": 2.0, "rotation_deg": 0.0, "id": 2})
        assert _result(ws, 2)["ok"]
