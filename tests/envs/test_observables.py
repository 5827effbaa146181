"""The state vector's observables: each defined once, in the order the config names them."""

import numpy as np
import pytest

from kvd.config import BASE_STATE_FEATURES
from kvd.envs.observables import (
    OBSERVABLES,
    PATH_AHEAD_MM,
    STATE_BOUND,
    StateView,
    entry_names,
    select,
    state_vector,
)


def _view(rng, **kw):
    path = np.cumsum(rng.uniform(0.0, 1.5, (200, 2)), axis=0) + 50.0
    base = dict(
        tip_px=path[40] + rng.normal(0, 3, 2),
        tip_delta_px=rng.normal(0, 5, 2),
        target_px=path[-1],
        path_px=path,
        path_index=40,
        frame_size_px=np.array([612.0, 512.0]),
        mm_per_px=0.36,
        remaining_px=900.0,
        remaining_total_px=1500.0,
        accumulated_mm=55.0,
        forward_range_mm=400.0,
        backward_range_mm=20.0,
        max_translation_mm=20.0,
        last_action=rng.uniform(-1, 1, 2),
        steps=7,
        max_episode_steps=50,
        lookahead_mm=10.0,
        heading=np.array([0.6, -0.8]),
        slack_mm=12.0,
    )
    base.update(kw)
    return StateView(**base)


def _old_state_vector(v, heading=False, slack=False, near=False, ahead=False):
    """The state vector as the env built it before the registry (one np.concatenate)."""
    path, j, mm = v.path_px, v.path_index, v.mm_per_px

    def at(d):
        return path[min(j + max(int(round(d / mm)), 1), len(path) - 1)]

    direction = at(v.lookahead_mm) - path[j]
    n = float(np.hypot(*direction))
    direction = direction / n if n > 0 else np.zeros(2)
    span = v.forward_range_mm + v.backward_range_mm
    state = np.concatenate(
        [
            2.0 * v.tip_px / v.frame_size_px - 1.0,
            v.tip_delta_px * mm / v.max_translation_mm,
            np.clip((path[j] - v.tip_px) * mm / 10.0, -3.0, 3.0),
            direction,
            (v.target_px - v.tip_px) * mm / 100.0,
            [
                v.remaining_px / v.remaining_total_px,
                2.0 * (v.accumulated_mm + v.backward_range_mm) / span - 1.0,
            ],
            v.last_action,
            [v.steps / v.max_episode_steps],
            v.heading if heading else [],
            [v.slack_mm / 100.0] if slack else [],
            np.clip((v.target_px - v.tip_px) * mm / 10.0, -2.0, 2.0) if near else [],
            *[
                np.clip((at(d) - v.tip_px) * mm / 40.0, -2.0, 2.0)
                for d in (PATH_AHEAD_MM if ahead else ())
            ],
        ]
    )
    return np.clip(state, -STATE_BOUND, STATE_BOUND).astype(np.float32)


def test_every_observable_computes_as_many_values_as_it_names():
    v = _view(np.random.default_rng(0))
    for name, o in OBSERVABLES.items():
        assert np.asarray(o.compute(v)).reshape(-1).shape == (len(o.entries),), name
    names = [e for o in OBSERVABLES.values() for e in o.entries]
    assert len(names) == len(set(names))  # entry names are unique across observables


@pytest.mark.parametrize(
    "flags",
    [
        (),
        ("tip_heading",),
        ("tip_heading", "slack"),
        ("near_target", "path_ahead"),
        ("tip_heading", "slack", "near_target", "path_ahead"),
    ],
)
def test_the_registry_gives_the_vector_of_before_bit_for_bit(flags):
    rng = np.random.default_rng(len(flags))
    for _ in range(20):
        v = _view(rng, path_index=int(rng.integers(0, 199)))
        new = state_vector(select([*BASE_STATE_FEATURES, *flags]), v)
        old = _old_state_vector(
            v,
            "tip_heading" in flags,
            "slack" in flags,
            "near_target" in flags,
            "path_ahead" in flags,
        )
        np.testing.assert_array_equal(new, old)


def test_order_follows_the_config_and_unknown_names_are_refused():
    assert entry_names(["time", "tip"]) == ("time", "tip_x", "tip_y")
    v = _view(np.random.default_rng(1))
    a = state_vector(select(["tip", "time"]), v)
    b = state_vector(select(["time", "tip"]), v)
    np.testing.assert_array_equal(a, b[[1, 2, 0]])
    with pytest.raises(ValueError, match="unknown state features \\['tipp'\\]"):
        select(["tipp"])
    far = _view(np.random.default_rng(2), tip_delta_px=np.array([1e6, -1e6]))
    assert np.abs(state_vector(select(["tip_delta"]), far)).max() == STATE_BOUND
