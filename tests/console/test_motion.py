"""The console's stoppable platform: chunked moves add up, refusals stay whole, STOP cuts."""

from __future__ import annotations

import threading

import pytest

from kvd.console.motion import ChunkConfig, StoppablePlatform, combine_reports
from kvd.envs.testing import FakePlatform
from kvd.platform import MotionReport
from kvd.robot import ActionLimits


class Recording(FakePlatform):
    def __init__(self, limits: ActionLimits | None = None) -> None:
        super().__init__(limits=limits)
        self.calls: list[tuple[float, float]] = []

    def move(self, translation_mm: float, rotation_deg: float) -> MotionReport:
        self.calls.append((translation_mm, rotation_deg))
        return super().move(translation_mm, rotation_deg)


def test_a_move_runs_as_chunks_rotation_first_and_reports_the_whole():
    inner = Recording()
    p = StoppablePlatform(inner, ActionLimits(), ChunkConfig(chunk_mm=2.0, chunk_deg=10.0))
    r = p.move(5.0, -25.0)
    assert inner.calls == [(0.0, -25 / 3)] * 3 + [(5 / 3, 0.0)] * 3
    assert r.translation_mm == pytest.approx(5.0) and r.rotation_deg == pytest.approx(-25.0)
    assert r.commanded_translation_mm == 5.0 and not r.refused
    assert p.accumulated_translation_mm == pytest.approx(5.0)
    assert p.rotation_deg == pytest.approx(-25.0)


def test_a_move_out_of_range_goes_whole_to_the_guard():
    limits = ActionLimits(backward_range_mm=3.0)
    inner = Recording(limits)
    p = StoppablePlatform(inner, limits, ChunkConfig(chunk_mm=1.0))
    r = p.move(-5.0, 0.0)
    assert inner.calls == [(-5.0, 0.0)]  # not the 3 chunks that would still fit
    assert r.refused and r.translation_mm == 0.0
    assert p.accumulated_translation_mm == 0.0


def test_stop_ends_the_move_after_the_chunk_in_progress():
    inner = Recording()
    stop = threading.Event()
    p = StoppablePlatform(inner, ActionLimits(), ChunkConfig(chunk_mm=2.0), interrupt=stop)
    stop.set()
    r = p.move(20.0, 0.0)
    assert len(inner.calls) == 1
    assert r.translation_mm == pytest.approx(2.0) and "stopped after" in r.message


def test_combined_reports_sum_and_flag():
    parts = [
        MotionReport(1, 0, 1, 0, 60, 0, stalled=False, tip_advance_mm=1.0),
        MotionReport(1, 0, 0.5, 0, 30, 0, stalled=True, tip_advance_mm=0.2, message="stalled"),
    ]
    r = combine_reports(2.0, 0.0, parts)
    assert r.translation_mm == 1.5 and r.push_time_ms == 90 and r.stalled
    assert r.tip_advance_mm == pytest.approx(1.2) and r.message == "stalled"


def test_chunk_config_names_the_field():
    with pytest.raises(ValueError, match="chunk_mm"):
        ChunkConfig(chunk_mm=-1.0)
    with pytest.raises(ValueError, match="time_scale"):
        ChunkConfig(time_scale=float("nan"))
