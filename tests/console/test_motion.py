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
    stop = threading.Event()

    class StopDuringTheFirstChunk(Recording):
        def move(self, translation_mm: float, rotation_deg: float) -> MotionReport:
            stop.set()  # the operator presses STOP while this chunk runs
            return super().move(translation_mm, rotation_deg)

    inner = StopDuringTheFirstChunk()
    p = StoppablePlatform(inner, ActionLimits(), ChunkConfig(chunk_mm=2.0), interrupt=stop)
    r = p.move(20.0, 0.0)
    assert len(inner.calls) == 1
    assert r.translation_mm == pytest.approx(2.0) and "stopped after" in r.message
    assert r.interrupted


def test_after_a_stop_nothing_moves_until_it_is_cleared():
    from kvd.console.motion import MotionStopped

    inner = Recording()
    stop = threading.Event()
    p = StoppablePlatform(inner, ActionLimits(), ChunkConfig(chunk_mm=2.0), interrupt=stop)
    p.move(10.0, 0.0)
    stop.set()
    r = p.move(-4.0, 0.0)
    assert r.interrupted and r.translation_mm == 0.0 and not r.refused
    assert len(inner.calls) == 5  # the first move's chunks only
    # A reset retracts through the same chunks: it does not start while STOP holds.
    with pytest.raises(MotionStopped):
        p.reset()
    assert inner.accumulated_translation_mm == pytest.approx(10.0)
    stop.clear()
    p.reset()
    assert inner.calls[5:] == [(-2.0, 0.0)] * 5  # retracted in chunks, then reset
    assert p.accumulated_translation_mm == 0.0


def test_a_stop_in_the_last_chunk_still_marks_the_move_interrupted():
    stop = threading.Event()

    class StopNow(Recording):
        def move(self, translation_mm: float, rotation_deg: float) -> MotionReport:
            stop.set()
            return super().move(translation_mm, rotation_deg)

    p = StoppablePlatform(StopNow(), ActionLimits(), ChunkConfig(chunk_mm=2.0), interrupt=stop)
    r = p.move(1.5, 0.0)  # one chunk: done, but a loop of moves must end here
    assert r.translation_mm == pytest.approx(1.5) and r.interrupted


def test_the_wrapper_forwards_what_it_does_not_change():
    inner = Recording()
    p = StoppablePlatform(inner, ActionLimits())
    assert p.calibration == inner.calibration and p.sheath_px is inner.sheath_px
    assert p.phantom is inner.phantom and p.unwrapped is inner
    assert p.capture().shape == (inner.calibration.height_px, inner.calibration.width_px)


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
