"""Table I rendering: the paper's columns, ± formatting, bold on the best."""

from __future__ import annotations

from kvd.evaluation import ablation_table, format_mean_std, metrics_table


def _summary(sr, reward, length, movement, boundary, retract, n=20):
    def ms(m, s=1.0):
        return {"mean": m, "std": s}

    return {
        "n_episodes": n,
        "metrics": {
            "sr_pct": ms(sr, 0.0),
            "episode_reward": ms(reward),
            "episode_length": ms(length),
            "movement_distance_mm": ms(movement),
            "boundary_distance_px": ms(boundary),
            "retracement_distance_mm": ms(retract),
            "boundary_distance_mm": ms(boundary / 20),
            "boundary_distance_ndt": ms(None, None),  # NaN saved as JSON null
            "procedure_time_s": ms(40.0),
        },
    }


def _row(table: str, name: str) -> list[str]:
    line = next(ln for ln in table.splitlines() if f"| {name} (n=" in ln)
    return [c.strip() for c in line.strip("|").split("|")]


def test_format_mean_std():
    assert format_mean_std(12.345, 4.56) == "12.3 ± 4.6"
    assert format_mean_std(100.0, None, 0) == "100"
    assert format_mean_std(float("nan"), 1.0) == "-"
    assert format_mean_std(None, None) == "-"


def test_ablation_table_columns_bold_and_reward_groups():
    results = {
        "LSA": {
            "baseline": _summary(65, -125.3, 23.9, 190.8, 46.4, 0.0),
            "pc+eo": _summary(100, 17.7, 8.2, 141.6, 56.7, 3.5),
            "kvd": _summary(100, 7.4, 8.2, 143.2, 59.5, 2.6),
        }
    }
    t = ablation_table(results)
    header = t.splitlines()[0]
    for title in (
        "SR % ↑",
        "Episode reward ↑",
        "Episode length ↓",
        "Movement distances (mm) ↓",
        "Boundary distances (px) ↑",
        "Retracement distances (mm) ↓",
        "Procedure time (s) ↓",
    ):
        assert title in header
    base, eo, kvd = _row(t, "baseline"), _row(t, "pc+eo"), _row(t, "kvd")
    # columns: Task, Method, PC, EO, PNR, SR, reward, length, movement, boundary, retraction, ...
    assert base[2:5] == ["", "", ""] and kvd[2:5] == ["✓", "✓", "✓"] and eo[2:5] == ["✓", "✓", ""]
    assert base[5] == "65" and eo[5] == kvd[5] == "**100**"  # ties all bold
    # Rewards: best within each reward model (Euclidean † vs PNR), as the paper does.
    assert eo[6] == "**17.7 ± 1.0** †" and base[6] == "-125.3 ± 1.0 †"
    assert kvd[6] == "**7.4 ± 1.0**"
    assert eo[7] == kvd[7] == "**8.2 ± 1.0**" and base[7] == "23.9 ± 1.0"
    assert eo[8] == "**141.6 ± 1.0**" and kvd[8] == "143.2 ± 1.0"
    assert kvd[9] == "**59.5 ± 1.0**" and eo[9] == "56.7 ± 1.0"
    assert base[10] == "**0.0 ± 1.0**"  # lowest retraction
    assert kvd[12] == "-"  # missing value, never bold


def test_metrics_table_lists_every_column():
    t = metrics_table(_summary(100, 7.4, 8.2, 143.2, 59.5, 2.6, n=3))
    assert "| SR % ↑ | 100 |" in t and "| Episode length ↓ | 8.2 ± 1.0 |" in t
    assert "| Episodes | 3 |" in t
