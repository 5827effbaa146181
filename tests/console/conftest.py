"""Fixtures of the console tests: sessions over the fake platform, a waiting helper."""

from __future__ import annotations

import time
from collections.abc import Callable

import pytest

pytest.importorskip("fastapi")


def wait_for(predicate: Callable[[], object], timeout_s: float = 15.0, what: str = "") -> object:
    """Poll ``predicate`` until it is truthy (the session works in its own thread)."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what or predicate}")
        time.sleep(0.01)


@pytest.fixture
def make_session(tmp_path):
    """A factory of console sessions over the fake platform (closed after the test)."""
    from kvd.console import ConsoleConfig, ConsoleSession
    from kvd.console.demos import DemonstrationWriter
    from kvd.envs.testing import FakePlatform

    sessions = []

    def make(name: str = "s1", *, demos: bool = True, policies=None, **config):
        config.setdefault("live_fps", 0.0)
        config.setdefault("view_width_px", 160)
        out = tmp_path / name
        writer = DemonstrationWriter(out / "minari", name) if demos else None
        s = ConsoleSession(
            FakePlatform(),
            out,
            config=ConsoleConfig(**config),
            demos=writer,
            policies=policies,
            info={"platform": "fake"},
        )
        sessions.append(s)
        return s

    yield make
    for s in sessions:
        s.close()
