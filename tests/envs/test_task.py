"""Reward terms against hand-computed values (paper units: full-resolution px)."""

import math

import numpy as np
import pytest

from kvd.envs.task import (
    nearest_path_point,
    path_deviation_term,
    remaining_path_length,
    step_reward,
)

PATH = np.array([[0.0, 0.0], [30.0, 0.0], [30.0, 40.0], [30.0, 100.0]])
KW = dict(success_reward=50.0, boundary_penalty=-20.0, w1=0.005, w2=0.01, euclidean_weight=0.01)


def test_nearest_point_and_remaining_length():
    j, d = nearest_path_point(np.array([33.0, 44.0]), PATH)
    assert j == 2 and d == pytest.approx(5.0)
    assert remaining_path_length(PATH, 0) == pytest.approx(30 + 40 + 60)
    assert remaining_path_length(PATH, 2) == pytest.approx(60.0)
    assert remaining_path_length(PATH, 3) == 0.0


def test_pnr_continuous_reward_matches_paper_formula():
    tip = np.array([33.0, 44.0])
    j, d = nearest_path_point(tip, PATH)
    r, terms = step_reward(
        "pnr",
        success=False,
        out_of_range=False,
        distance_to_path_px=d,
        remaining_px=remaining_path_length(PATH, j),
        distance_to_target_px=123.0,
        **KW,
    )
    expected = -(math.exp(0.005 * 5.0) + 0.01 * 60.0)
    assert r == pytest.approx(expected)
    assert terms["reward_path_deviation"] == pytest.approx(-math.exp(0.025))
    assert terms["reward_path_remaining"] == pytest.approx(-0.6)
    assert terms["reward_euclidean"] == 0.0
    assert path_deviation_term(0.0, 0.005) == 1.0


def test_terminal_cases_take_precedence():
    args = dict(distance_to_path_px=3.0, remaining_px=10.0, distance_to_target_px=5.0, **KW)
    r, t = step_reward("pnr", success=True, out_of_range=True, **args)
    assert r == 50.0 and t["reward_success"] == 50.0 and t["reward_boundary"] == 0.0
    r, t = step_reward("euclidean", success=False, out_of_range=True, **args)
    assert r == -20.0 and t["reward_boundary"] == -20.0
    r, t = step_reward("euclidean", success=False, out_of_range=False, **args)
    assert r == pytest.approx(-0.05) and t["reward_euclidean"] == pytest.approx(-0.05)
    with pytest.raises(ValueError, match="reward model"):
        step_reward("nope", success=False, out_of_range=False, **args)
