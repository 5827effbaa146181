"""Console sessions on the fake platform: autonomous trials, take-over, STOP inside a policy
move, the saved trials and Minari episodes, and the efficiency table built from them."""

from __future__ import annotations

import json
import os
import time

import numpy as np
import pytest

from kvd.cli.main import main
from kvd.console import ChunkConfig, ConsoleError, PolicyChoice
from tests.console.conftest import wait_for
from tests.helpers import train_tiny_policy

minari = pytest.importorskip("minari")


@pytest.fixture(scope="module")
def tiny_policy(tmp_path_factory):
    return train_tiny_policy(tmp_path_factory.mktemp("policy"), max_episode_steps=6)


def _ended(session):
    return wait_for(
        lambda: (s := session.state())["trial"] and not s["trial"]["active"] and s,
        what="the trial to end",
    )


def _load_episodes(session):
    os.environ["MINARI_DATASETS_PATH"] = str(session.out_dir / "minari")
    try:
        ids = sorted(minari.list_local_datasets())
        return {i: minari.load_dataset(i) for i in ids}
    finally:
        del os.environ["MINARI_DATASETS_PATH"]


def test_manual_trial_is_saved_with_its_demonstration(make_session):
    s = make_session()
    s.start_trial("manual", "LSA").result(timeout=30)
    reports = [s.move(3.0, 10.0 * (-1) ** i).result(timeout=10) for i in range(4)]
    assert all(not r["refused"] for r in reports)
    s.stop()
    state = _ended(s)
    assert state["trial"]["steps"] == 4 and state["trials_done"] == 1
    saved = json.loads((s.out_dir / "trials" / "trial_0001.json").read_text())
    meta = saved["meta"]["trial"]
    assert meta["mode"] == "manual" and meta["target"] == "LSA" and meta["wall_time_s"] > 0
    assert [st["actor"] for st in saved["steps"]] == ["operator"] * 4
    assert saved["steps"][0]["action"] == pytest.approx([3.0 / 20.0, 10.0 / 90.0], abs=1e-6)
    (dataset,) = _load_episodes(s).values()
    assert meta["minari"]["dataset_id"] == dataset.spec.dataset_id
    (episode,) = list(dataset.iterate_episodes())
    assert len(episode.actions) == 4 and len(episode.observations) == 5
    assert episode.observations.shape[1:] == (128, 128, 3)
    assert np.allclose(episode.rewards, [st["reward"] for st in saved["steps"]])
    assert episode.truncations[-1] and not episode.terminations[-1]  # stopped
    assert list(episode.infos["actor"]) == [b"reset"] + [b"operator"] * 4
    assert np.allclose(episode.infos["tip_px"][1:], [st["tip_px"] for st in saved["steps"]])


def test_a_second_trial_needs_the_first_to_end(make_session):
    s = make_session()
    s.start_trial("manual", "LCA").result(timeout=30)
    with pytest.raises(ConsoleError, match="running"):
        s.start_trial("manual", "LCA").result(timeout=10)
    with pytest.raises(ConsoleError, match="target"):
        s.start_trial("manual", "XYZ")
    with pytest.raises(ConsoleError, match="policy"):
        s.start_trial("autonomous", "LCA", "nope")


def test_autonomous_trial_runs_the_policy_and_records_it(make_session, tiny_policy):
    s = make_session(policies=[PolicyChoice("tiny", {"*": tiny_policy})])
    s.start_trial("autonomous", "LSA", "tiny").result(timeout=60)
    state = _ended(s)
    assert state["trial"]["mode"] == "autonomous"
    assert 1 <= state["trial"]["steps"] <= 6  # the policy's own step limit
    saved = json.loads((s.out_dir / "trials" / "trial_0001.json").read_text())
    assert {st["actor"] for st in saved["steps"]} == {"policy"}
    assert all(st["policy_ms"] > 0 for st in saved["steps"])
    assert state["last_step"]["actor"] == "policy" and len(state["last_step"]["action"]) == 2
    (dataset,) = _load_episodes(s).values()
    (episode,) = list(dataset.iterate_episodes())
    # The nav env's own observation (below the encoder), not the policy's features.
    assert episode.observations.shape[1:] == (40, 40, 3)
    assert len(episode.actions) == state["trial"]["steps"]


def test_stop_cuts_a_paced_policy_move(make_session, tiny_policy):
    # Paced at 20 x the motor time, one chunk takes ~2.4 s: a STOP that waited for the whole
    # step would not be seen for many seconds.
    s = make_session(
        policies=[PolicyChoice("tiny", {"*": tiny_policy})],
        chunk=ChunkConfig(chunk_mm=2.0, chunk_deg=10.0, time_scale=20.0),
    )
    s.start_trial("autonomous", "LSA", "tiny").result(timeout=60)
    wait_for(lambda: s.state()["busy"] is None and s.state()["trial"]["active"])
    s.stop()
    state = wait_for(
        lambda: (st := s.state())["trial"] and not st["trial"]["active"] and st, timeout_s=5.0
    )
    assert state["trial"]["end_reason"] == "stopped: STOP"
    assert state["trial"]["steps"] <= 1


def test_the_operator_takes_over(make_session, tiny_policy):
    s = make_session(
        policies=[PolicyChoice("tiny", {"*": tiny_policy})],
        chunk=ChunkConfig(chunk_mm=2.0, chunk_deg=10.0, time_scale=20.0),
    )
    s.start_trial("autonomous", "LSA", "tiny").result(timeout=60)
    s.take_over().result(timeout=10)
    state = s.state()
    assert state["trial"]["mode"] == "takeover" and state["trial"]["active"]
    s.platform.config = ChunkConfig(time_scale=0.0)  # the operator's moves unpaced (fast test)
    first = state["trial"]["steps"]
    for _ in range(3):
        assert not s.move(2.0, 0.0).result(timeout=10)["refused"]
    s.stop()
    state = _ended(s)
    saved = json.loads((s.out_dir / "trials" / "trial_0001.json").read_text())
    assert saved["meta"]["trial"]["takeover_step"] == first
    actors = [st["actor"] for st in saved["steps"]]
    assert actors == ["policy"] * first + ["operator"] * 3


def test_the_efficiency_table_from_console_trials(make_session, tiny_policy, capsys):
    s = make_session(policies=[PolicyChoice("tiny", {"*": tiny_policy})])
    s.start_trial("manual", "LSA").result(timeout=30)
    s.move(4.0, 0.0).result(timeout=10)
    s.stop()
    _ended(s)
    s.start_trial("autonomous", "LSA", "tiny").result(timeout=60)
    wait_for(lambda: s.state()["trials_done"] == 2)
    assert main(["table", "--trials", str(s.out_dir)]) == 0
    out = capsys.readouterr().out
    assert "| LSA | MSC | 0/1 |" in out and "| LSA | KVD |" in out
    for name in ("efficiency.md", "efficiency.png", "efficiency.json"):
        assert (s.out_dir / name).is_file()
    data = json.loads((s.out_dir / "efficiency.json").read_text())
    assert {t["mode"] for t in data["trials"]} == {"manual", "autonomous"}
    assert main(["table", "--trials", str(s.out_dir / "nothing")]) == 2


def test_every_state_that_counts_a_key_move_names_its_press(make_session):
    # A page measures key -> move latency from the state that reports its press done; a
    # state that counted the move before naming the press lost the measure of that press.
    s = make_session(repeat_delay_s=60.0)  # taps, never held repeats
    s.start_trial("manual", "LSA").result(timeout=30)
    seen: list[tuple[int, int]] = []
    start = s.state()["moves"]

    def note() -> None:
        state = s.state()
        seen.append((state["moves"], state["last_press"]))

    remove = s.add_listener(note)
    try:
        for press in range(1, 6):
            moves = s.state()["moves"]
            s.jog(1.0, 0.0, 0.5, press)
            s.jog(0.0, 0.0, 0.5, press)  # released at once, as a tap
            wait_for(lambda m=moves: s.state()["moves"] > m, what=f"press {press} to move")
    finally:
        remove()
    first_seen = {}
    for moves, press in seen:
        first_seen.setdefault(moves, press)
    assert [first_seen.get(start + k) for k in range(1, 6)] == [1, 2, 3, 4, 5]


def _insert(s, total_mm: float) -> None:
    """A manual trial that pushes the wire ``total_mm`` in, then ends (STOP)."""
    s.start_trial("manual", "LSA").result(timeout=30)
    for _ in range(round(total_mm / 5.0)):
        assert not s.move(5.0, 0.0).result(timeout=10)["refused"]
    s.stop()
    _ended(s)
    wait_for(lambda: s.state()["busy"] is None and not s.interrupt.is_set())


def _idle(s) -> None:
    wait_for(lambda: not s._commands and s.state()["busy"] is None, what="the worker idle")
    time.sleep(0.2)  # anything still to run would start now
    wait_for(lambda: not s._commands and s.state()["busy"] is None, what="the worker idle")


def test_stop_ends_a_retraction(make_session):
    s = make_session()
    _insert(s, 20.0)
    # Paced like the robot: each 2 mm chunk takes ~0.12 s, the whole retraction ~1.2 s.
    s.platform.config = ChunkConfig(chunk_mm=2.0, time_scale=1.0)
    fut = s.retract()
    wait_for(lambda: s.inner.accumulated_translation_mm < 19.0, what="the retraction to start")
    s.stop()
    result = fut.result(timeout=10)
    assert result["interrupted"] and "STOP" in result["message"]
    _idle(s)
    left = s.inner.accumulated_translation_mm
    assert 14.0 <= left < 19.0  # the chunk in progress ended it; nothing ran after it
    assert result["remaining_mm"] == pytest.approx(left)
    # Nothing moves after a STOP until the operator acts: then the retraction may go on.
    assert s.retract().result(timeout=20)["remaining_mm"] == pytest.approx(0.0, abs=1e-6)


def test_stop_cancels_every_queued_command(make_session):
    s = make_session()
    _insert(s, 10.0)
    s.platform.config = ChunkConfig(chunk_mm=2.0, time_scale=1.0)
    retraction = s.retract()
    start = s.start_trial("manual", "LCA")
    move = s.move(3.0, 0.0)
    wait_for(lambda: s.state()["busy"] == "retracting", what="the retraction to run")
    s.stop("dead-man")
    for fut in (start, move):
        with pytest.raises(ConsoleError, match="cancelled by dead-man"):
            fut.result(timeout=10)
    assert retraction.result(timeout=10)["interrupted"]
    _idle(s)
    state = s.state()
    assert state["trials_done"] == 1 and not state["trial"]["active"]
    assert s.inner.accumulated_translation_mm > 0.0  # neither retracted to the end nor pushed
