"""Evaluation curves from a run's eval/evaluations.npz."""

import numpy as np
import pytest

from kvd.evaluation.plots import load_evaluations, plot_evaluations


def test_evaluation_curve_reads_success_rates_and_plots(tmp_path):
    run = tmp_path / "run"
    (run / "eval").mkdir(parents=True)
    succ = np.array([[0, 0, 1, 0], [1, 1, 0, 1], [1, 1, 1, 1]], dtype=bool)
    np.savez(
        run / "eval" / "evaluations.npz",
        timesteps=np.array([5, 10, 15]),
        results=np.zeros((3, 4)),
        ep_lengths=np.ones((3, 4)),
        successes=succ,
    )
    steps, sr = load_evaluations(run)
    assert steps.tolist() == [5, 10, 15] and sr.tolist() == [0.25, 0.75, 1.0]
    out = plot_evaluations({"a": run}, tmp_path / "fig" / "eval.png", title="t")
    assert out.is_file() and out.stat().st_size > 1000
    with pytest.raises(FileNotFoundError, match="--eval-every"):
        load_evaluations(tmp_path / "none")
