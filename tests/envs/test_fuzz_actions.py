"""Fuzzing env actions: NaN, inf, out of range, wrong shape or type end in ``ActionError``
before anything moves; valid actions step normally."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from kvd.config.migrate import legacy_env_config
from kvd.envs import ActionError, GuidewireNavEnv
from kvd.envs.testing import FakePlatform
from tests.helpers import fuzz_examples


class CountingPlatform(FakePlatform):
    moves = 0

    def move(self, translation_mm, rotation_deg):
        self.moves += 1
        return super().move(translation_mm, rotation_deg)


@pytest.fixture(scope="module")
def env():
    platform = CountingPlatform()
    e = GuidewireNavEnv(
        legacy_env_config(observation="raw", obs_width_px=40, obs_height_px=32), platform=platform
    )
    e.reset(seed=0)
    yield e, platform
    e.close()


actions = st.one_of(
    hnp.arrays(
        st.sampled_from([np.float32, np.float64]),
        hnp.array_shapes(min_dims=0, max_dims=3, max_side=3),
        elements=st.floats(allow_nan=True, allow_infinity=True, width=32),
    ),
    hnp.arrays(np.int64, st.sampled_from([(2,), (1, 2), (3,)]), elements=st.integers(-3, 3)),
    st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=3),
    st.tuples(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5)),
    st.sampled_from([None, "push", {"t": 1.0}, [[0.5, 0.5]], [1.0 + 1e-7, -1.0]]),
)


@settings(max_examples=fuzz_examples(1.0))
@given(action=actions)
def test_fuzz_actions_step_or_are_refused_before_moving(env, action):
    e, platform = env
    try:
        a = np.asarray(action, dtype=np.float64)
        valid = a.size == 2 and bool(np.isfinite(a).all()) and float(np.abs(a).max()) <= 1 + 1e-6
    except (TypeError, ValueError):
        valid = False
    before = platform.moves
    if not valid:
        with pytest.raises(ActionError, match="action"):
            e.step(action)
        assert platform.moves == before, "a refused action must not reach the platform"
        return
    obs, reward, terminated, truncated, info = e.step(action)
    assert np.isfinite(reward) and e.observation_space.contains(obs)
    assert abs(info["commanded_translation_mm"]) <= e.config.task.max_translation_mm
    if terminated or truncated:
        e.reset()
