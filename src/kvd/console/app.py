"""The console's web server: one static page, the live view and the control link (FastAPI).

Routes (every one needs the session token, as Jupyter's do: ``?token=...`` in the URL the
console prints, then a same-site cookie named after the console's port, so two consoles on
one host keep their own; ``Authorization: token ...`` also works). The page removes the token
from the address bar once loaded, and every response says ``Referrer-Policy: no-referrer``:

- ``GET /``: the page (``static/index.html``; ``/static/`` has its script and style);
- ``GET /api/state``: the session state as JSON (what the page shows);
- ``WS /ws/view``: any number of watchers; the server sends the state (JSON text) whenever it
  changes and the live frame (binary JPEG) whenever there is a new one; a watcher may send
  ``{"type": "overlays", "on": [...]}`` and ``{"type": "stop"}`` (STOP is everyone's);
- ``WS /ws/control``: the one controlling page (a second is refused with close code 4409).
  Commands: ``heartbeat``, ``jog``, ``start``, ``move``, ``takeover``, ``retract``, ``stop``,
  ``select_target``; those with an ``id`` get a ``result``. If the link drops or falls
  silent for ``deadman_s`` (the page sends a heartbeat every 0.5 s), the session stops the
  robot, ends the trial and cancels what the link had queued (dead-man); start and move are
  refused while no page controls.

The protocol is written out in ``docs/console.md``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import secrets
import socket
import threading
from collections import OrderedDict
from collections.abc import Iterator
from importlib import resources
from typing import Any
from urllib.parse import urlsplit

from kvd.console.session import ConsoleError, ConsoleSession
from kvd.console.view import OVERLAYS, encode_jpeg, render_view
from kvd.evaluation.rollout import to_jsonable

CONSOLE_HINT = 'pip install "kvd[console]"  (or: pip install fastapi uvicorn websockets)'
try:  # at module level: FastAPI reads the endpoints' annotations from this module's names
    from fastapi import FastAPI, Request, WebSocket, WebSocketDisconnect
    from fastapi.responses import HTMLResponse, JSONResponse, PlainTextResponse
    from fastapi.staticfiles import StaticFiles
except ImportError as _exc:
    raise ImportError(f"kvd console needs FastAPI and uvicorn: {CONSOLE_HINT}") from _exc
COOKIE = "kvd_console_token"  # + "_<port>": browsers share cookies between ports of a host
#: Close codes of the control link.
CLOSE_UNAUTHORIZED, CLOSE_TAKEN, CLOSE_DEADMAN = 4401, 4409, 4408


def new_token() -> str:
    """A random session token (192 bits, URL-safe)."""
    return secrets.token_urlsafe(24)


def _token_ok(expected: str, given: str | None) -> bool:
    return bool(given) and secrets.compare_digest(str(given).encode(), expected.encode())


def cookie_name(port: int | None) -> str:
    """The token cookie of the console on ``port`` (``kvd_console_token_8765``)."""
    return f"{COOKIE}_{port}" if port else COOKIE


def _port(scope: Any) -> int | None:
    server = scope.get("server") or (None, None)
    return server[1] if len(server) > 1 else None


def _given_token(query: Any, headers: Any, cookies: Any, port: int | None) -> str | None:
    auth = headers.get("authorization", "")
    if auth.lower().startswith("token "):
        return auth[6:].strip()
    return query.get("token") or cookies.get(cookie_name(port))


def _same_origin(headers: Any) -> bool:
    """A browser's WebSocket from another site carries its Origin: refuse it (the cookie
    alone must not let a foreign page drive the robot)."""
    origin = headers.get("origin")
    if not origin:
        return True  # not a browser (scripts, tests)
    return urlsplit(origin).netloc == headers.get("host", "")


class _JpegCache:
    """JPEGs of the latest frames per overlay choice, shared by all watchers."""

    def __init__(self, size: int = 8) -> None:
        self._items: OrderedDict[tuple, bytes] = OrderedDict()
        self._size = size
        self._lock = threading.Lock()

    def get(self, session: ConsoleSession, view: Any, overlays: frozenset[str]) -> bytes:
        key = (view.seq, overlays)
        with self._lock:
            if key in self._items:
                return self._items[key]
        cfg = session.config
        data = encode_jpeg(render_view(view, cfg.view_width_px, overlays), cfg.jpeg_quality)
        with self._lock:
            self._items[key] = data
            while len(self._items) > self._size:
                self._items.popitem(last=False)
        return data


def create_app(session: ConsoleSession, token: str, *, deadman_s: float = 2.0) -> Any:
    """The FastAPI app of a console session.

    Args:
        session: The running session.
        token: The token every request must carry.
        deadman_s: Silence on the control link after which the robot is stopped.
    """
    static = resources.files("kvd.console") / "static"
    app = FastAPI(title="kvd console", docs_url=None, redoc_url=None, openapi_url=None)
    cache = _JpegCache()
    control: dict[str, Any] = {"ws": None}
    control_lock = asyncio.Lock()

    @app.middleware("http")
    async def require_token(request: Request, call_next: Any) -> Any:
        port = _port(request.scope)
        given = _given_token(request.query_params, request.headers, request.cookies, port)
        if not _token_ok(token, given):
            response: Any = PlainTextResponse(
                "kvd console: a valid token is required (open the URL the console printed)",
                status_code=403,
            )
        else:
            response = await call_next(request)
            if request.query_params.get("token"):
                response.set_cookie(cookie_name(port), token, httponly=True, samesite="strict")
        response.headers["Cache-Control"] = "no-store"
        response.headers["X-Frame-Options"] = "DENY"
        response.headers["Referrer-Policy"] = "no-referrer"
        # 'self' covers the page's own ws:// and wss:// (CSP level 3), nothing else.
        response.headers["Content-Security-Policy"] = (
            "default-src 'self'; img-src 'self' blob: data:; connect-src 'self'"
        )
        return response

    @app.get("/", response_class=HTMLResponse)
    async def index() -> Any:
        return HTMLResponse((static / "index.html").read_text(encoding="utf-8"))

    @app.get("/api/state")
    async def state() -> Any:
        return JSONResponse(session.state())

    app.mount("/static", StaticFiles(directory=str(static)), name="static")

    def ws_allowed(ws: WebSocket) -> bool:
        given = _given_token(ws.query_params, ws.headers, ws.cookies, _port(ws.scope))
        return _token_ok(token, given) and _same_origin(ws.headers)

    @contextlib.contextmanager
    def on_change(loop: asyncio.AbstractEventLoop, event: asyncio.Event) -> Iterator[None]:
        def notify() -> None:
            with contextlib.suppress(RuntimeError):  # the loop has closed
                loop.call_soon_threadsafe(event.set)

        remove = session.add_listener(notify)
        try:
            yield
        finally:
            remove()

    @app.websocket("/ws/view")
    async def view(ws: WebSocket) -> None:
        if not ws_allowed(ws):
            await ws.close(code=CLOSE_UNAUTHORIZED)
            return
        await ws.accept()
        overlays = frozenset(OVERLAYS)
        changed = asyncio.Event()
        loop = asyncio.get_running_loop()

        async def receive() -> None:
            nonlocal overlays
            while True:
                msg = _parse(await ws.receive_text())
                if msg.get("type") == "stop":
                    session.stop("STOP (watcher)")
                elif msg.get("type") == "overlays":
                    overlays = frozenset(str(o) for o in msg.get("on", []) if o in OVERLAYS)
                    changed.set()

        reader = asyncio.create_task(receive())
        sent_version, sent_seq, sent_overlays = -1, -1, overlays
        try:
            with on_change(loop, changed):
                while not reader.done():
                    changed.clear()  # before looking: a change from now on wakes the wait
                    sent = False
                    if session.version != sent_version:
                        st = session.state()
                        sent_version = st["version"]
                        await ws.send_text(json.dumps(st))
                        sent = True
                    v = session.latest_view()
                    if v.seq != sent_seq or overlays != sent_overlays:
                        sent_seq, sent_overlays = v.seq, overlays
                        data = await asyncio.to_thread(cache.get, session, v, overlays)
                        await ws.send_bytes(data)
                        sent = True
                    if not sent:
                        with contextlib.suppress(asyncio.TimeoutError):
                            await asyncio.wait_for(changed.wait(), timeout=1.0)
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            reader.cancel()

    @app.websocket("/ws/control")
    async def control_link(ws: WebSocket) -> None:
        if not ws_allowed(ws):
            await ws.close(code=CLOSE_UNAUTHORIZED)
            return
        async with control_lock:
            taken = control["ws"] is not None
            if not taken:
                control["ws"] = ws
        await ws.accept()
        if taken:
            await ws.send_text(
                json.dumps({"type": "control", "granted": False, "reason": "another page controls"})
            )
            await ws.close(code=CLOSE_TAKEN, reason="another page controls")
            return
        link = session.attach_control()  # watchers learn that someone controls
        await ws.send_text(json.dumps({"type": "control", "granted": True}))
        pending: set[asyncio.Task] = set()
        reason = "control connection lost"
        try:
            while True:
                try:
                    text = await asyncio.wait_for(ws.receive_text(), timeout=deadman_s)
                except asyncio.TimeoutError:
                    reason = f"control link silent for {deadman_s:g} s (dead-man)"
                    await ws.close(code=CLOSE_DEADMAN, reason=reason)
                    break
                msg = _parse(text)
                task = await _command(session, ws, msg, link)
                if task is not None:
                    pending.add(task)
                    task.add_done_callback(pending.discard)
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            control["ws"] = None
            # STOP, and every command this link queued is cancelled: nothing it sent runs
            # without it (a queued start would otherwise run the policy unattended).
            session.detach_control(link, reason)

    return app


def _parse(text: str) -> dict[str, Any]:
    try:
        msg = json.loads(text)
    except json.JSONDecodeError:
        return {"type": "invalid", "text": text[:80]}
    return msg if isinstance(msg, dict) else {"type": "invalid", "text": text[:80]}


async def _command(session: ConsoleSession, ws: Any, msg: dict[str, Any], link: int) -> Any:
    """Carry out one control message of control link ``link``; commands with a future answer
    when it resolves."""
    kind = msg.get("type")
    ref = msg.get("id")

    async def reply(fut: Any) -> None:
        try:
            result = await asyncio.shield(asyncio.wrap_future(fut))
            out = {"type": "result", "id": ref, "ok": True, "result": result}
        except Exception as exc:
            out = {"type": "result", "id": ref, "ok": False, "error": str(exc)}
        with contextlib.suppress(Exception):  # the page may be gone
            await ws.send_text(json.dumps(to_jsonable(out)))

    try:
        if kind == "heartbeat":
            return None
        if kind == "stop":
            session.stop("STOP")
            return None
        if kind == "jog":
            session.jog(
                float(msg.get("push", 0.0)),
                float(msg.get("rotate", 0.0)),
                float(msg.get("speed", session.config.default_speed)),
                int(msg.get("press", 0)),
                link=link,
            )
            return None
        if kind == "select_target":
            session.select_target(str(msg.get("target")))
            return None
        if kind == "start":
            fut = session.start_trial(
                str(msg.get("mode")), str(msg.get("target")), msg.get("policy"), link=link
            )
        elif kind == "move":
            fut = session.move(
                float(msg.get("translation_mm", 0.0)),
                float(msg.get("rotation_deg", 0.0)),
                link=link,
            )
        elif kind == "takeover":
            fut = session.take_over(link=link)
        elif kind == "retract":
            fut = session.retract(link=link)
        else:
            raise ConsoleError(f"unknown command {kind!r}")
    except (ConsoleError, TypeError, ValueError) as exc:
        await ws.send_text(
            json.dumps({"type": "result", "id": ref, "ok": False, "error": str(exc)})
        )
        return None
    return asyncio.create_task(reply(fut))


# ----------------------------------------------------------------------------- serving


def bind(host: str, port: int) -> socket.socket:
    """A listening TCP socket (port 0: any free port).

    Raises:
        OSError: The address is taken or cannot be bound.
    """
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, port))
    sock.listen(64)
    return sock


def server_url(sock: socket.socket, host: str, token: str) -> str:
    """The URL the console prints: host and bound port, with the token."""
    port = sock.getsockname()[1]
    shown = "127.0.0.1" if host in ("0.0.0.0", "") else f"[{host}]" if ":" in host else host
    return f"http://{shown}:{port}/?token={token}"


class ServerThread:
    """Serve an app from a background thread (tests, benchmarks, screenshots).

    Args:
        app: The ASGI app.
        host: Address to bind.
        port: Port (0: any free one).
    """

    def __init__(self, app: Any, host: str = "127.0.0.1", port: int = 0) -> None:
        import uvicorn

        self.sock = bind(host, port)
        self.port = int(self.sock.getsockname()[1])
        self.host = host
        self.server = uvicorn.Server(
            uvicorn.Config(app, log_level="warning", lifespan="off", ws_ping_interval=None)
        )
        self.thread = threading.Thread(
            target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True
        )

    def __enter__(self) -> ServerThread:
        self.thread.start()
        while not self.server.started:
            if not self.thread.is_alive():
                raise RuntimeError("the console server did not start")
            threading.Event().wait(0.01)
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=10)
        self.sock.close()

    def url(self, token: str, path: str = "/") -> str:
        sep = "&" if "?" in path else "?"
        return f"http://{self.host}:{self.port}{path}{sep}token={token}"
