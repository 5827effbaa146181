"""Table I over seeds (mean, std, t-interval) and the paper's ordering claims."""

from __future__ import annotations

import json
import math

import pytest
from scipy import stats

from kvd.cli.main import main
from kvd.evaluation.claims import check_claims, claims_section, means_of
from kvd.evaluation.seeds import aggregate_seeds, seed_stat
from kvd.evaluation.tables import format_seed_stat, seed_table

KEYS = (
    "sr_pct",
    "episode_length",
    "movement_distance_mm",
    "boundary_distance_px",
    "retracement_distance_mm",
)
# The paper's Table I (SR, episode length, movement mm, boundary px, retraction mm).
PAPER = {
    "LSA": {
        "baseline": (65, 23.9, 190.8, 46.4, 0.0),
        "pc": (100, 13.0, 182.2, 44.5, 24.7),
        "pc+eo": (100, 8.2, 141.6, 56.7, 3.5),
        "pc+pnr": (100, 10.1, 148.7, 46.0, 5.9),
        "kvd": (100, 8.2, 143.2, 59.5, 2.6),
    },
    "LCA": {
        "baseline": (0, 16.8, 286.4, 42.22, 0.0),
        "pc": (100, 16.5, 228.4, 41.8, 35.2),
        "pc+eo": (100, 13.3, 187.0, 44.1, 13.3),
        "pc+pnr": (100, 13.3, 188.0, 46.6, 13.5),
        "kvd": (100, 11.0, 174.2, 52.2, 7.8),
    },
    "BCA": {
        "baseline": (15, 14.3, 271.7, 47.6, 0.0),
        "pc": (100, 14.6, 245.2, 49.8, 29.4),
        "pc+eo": (100, 10.4, 184.5, 53.5, 13.5),
        "pc+pnr": (100, 13.3, 228.6, 46.1, 23.0),
        "kvd": (100, 12.3, 226.0, 62.3, 6.4),
    },
}


def _summaries(table, shift=0.0, n=20):
    """``{target: {variant: summary}}`` with the values of ``table`` (+ ``shift`` on all but SR)."""
    return {
        t: {
            v: {
                "n_episodes": n,
                "metrics": {
                    k: {"mean": (x if k == "sr_pct" else x + shift), "std": 1.0}
                    for k, x in zip(KEYS, vals, strict=True)
                },
                "meta": {"tip": "oracle", "seeds": [0, n - 1]},
            }
            for v, vals in rows.items()
        }
        for t, rows in table.items()
    }


def test_seed_stat_matches_the_t_interval_and_clips_sr():
    s = seed_stat([80.0, 90.0, 100.0], bounds=(0.0, 100.0))
    assert s.mean == pytest.approx(90.0) and s.std == pytest.approx(10.0) and s.n == 3
    half = stats.t.ppf(0.975, 2) * 10.0 / math.sqrt(3)
    assert s.ci95 == (pytest.approx(90.0 - half), 100.0)  # 114.8 clipped to 100
    free = seed_stat([1.0, 2.0, None, float("nan"), 4.0])
    assert free.n == 3 and free.values == (1.0, 2.0, 4.0)
    assert free.ci95[1] == pytest.approx(
        free.mean + stats.t.ppf(0.975, 2) * free.std / math.sqrt(3)
    )
    one = seed_stat([5.0])
    assert one.mean == 5.0 and math.isnan(one.std) and format_seed_stat(one) == "5.0"
    assert format_seed_stat(seed_stat([])) == "-"
    assert format_seed_stat(s, 0) == "90 ± 10 [65, 100]"


def test_paper_table_meets_its_own_claims_except_pnr_boundary_on_bca():
    res = check_claims(means_of(_summaries(PAPER)))
    for t in ("LSA", "LCA", "BCA"):
        got = {c.claim: c.holds for c in res[t]}
        want = {"pnr_boundary_retraction": t != "BCA"}
        assert got == {
            "baseline_lowest_sr": True,
            "pc_all_100": True,
            "eo_shortens": True,
            "kvd_best": True,
            **want,
        }, t
    bca = {c.claim: c for c in res["BCA"]}["pnr_boundary_retraction"]
    assert [c.holds for c in bca.comparisons] == [False, True, True, True]
    assert "pc -> pc+pnr boundary 49.8 px -> 46.1 px ✗" in bca.comparisons[0].text
    kvd_bca = {c.claim: c for c in res["BCA"]}["kvd_best"]
    # BCA: best SR, boundary and retraction; episodes and movement are pc+eo's.
    assert [c.holds for c in kvd_bca.comparisons] == [True, False, False, True, True]


def test_claims_fail_or_stay_unknown_as_they_should():
    broken = {t: dict(rows) for t, rows in PAPER.items()}
    broken["LSA"]["pc"] = (95, 13.0, 182.2, 44.5, 24.7)  # a PC variant below 100%
    broken["LSA"]["baseline"] = (100, 23.9, 190.8, 46.4, 0.0)  # baseline not below
    broken["LCA"].pop("pc+eo")
    res = check_claims(means_of(_summaries(broken)))
    lsa = {c.claim: c.holds for c in res["LSA"]}
    assert lsa["pc_all_100"] is False and lsa["baseline_lowest_sr"] is False
    lca = {c.claim: c.holds for c in res["LCA"]}
    assert lca["eo_shortens"] is None and lca["pc_all_100"] is None  # pc+eo missing
    assert lca["baseline_lowest_sr"] is True  # over the PC variants there are


def test_seed_table_and_claims_section_per_seed_and_overall():
    per_seed = {0: _summaries(PAPER), 1: _summaries(PAPER, 1.0), 2: _summaries(PAPER, -1.0)}
    per_seed[2]["LCA"]["pc"]["metrics"]["sr_pct"]["mean"] = 90.0  # seed 2 breaks claim 2
    agg = aggregate_seeds(per_seed)
    st = agg["LSA"]["kvd"]["metrics"]["episode_length"]
    assert st.n == 3 and st.mean == pytest.approx(8.2) and st.std == pytest.approx(1.0)
    assert agg["LSA"]["kvd"]["seeds"] == [0, 1, 2] and agg["LSA"]["kvd"]["n_episodes"] == [20]
    table = seed_table(agg)
    row = next(ln for ln in table.splitlines() if ln.startswith("| LSA | kvd (3 seeds)"))
    assert "**8.2 ± 1.0 [5.7, 10.7]**" in row  # tied best length, bold
    lca_pc = next(ln for ln in table.splitlines() if ln.startswith("| LCA | pc (3 seeds)"))
    assert "96.7 ± 5.8 [82.3, 100.0]" in lca_pc
    text, data = claims_section(
        {s: means_of(r) for s, r in per_seed.items()},
        {
            t: {v: {k: c["metrics"][k].mean for k in KEYS} for v, c in r.items()}
            for t, r in agg.items()
        },
    )
    line = next(ln for ln in text.splitlines() if ln.startswith("| 2. Every PC variant"))
    assert "LCA" not in line and line.count("mean ✓, seeds 3/3") == 2
    assert "mean ✗, seeds 2/3 (not 2)" in line  # LCA: mean SR 96.7, seed 2 at 90
    pnr = next(ln for ln in text.splitlines() if ln.startswith("| 4. PNR"))
    assert pnr.endswith("mean ✗, seeds 0/3 |")  # BCA, as in the paper
    assert "does not hold: 2 (LCA), 4 (BCA)" in text
    assert data["claims"]["pc_all_100"]["LCA"]["per_seed"] == {"0": True, "1": True, "2": False}


def test_kvd_table_over_seeds_from_saved_tests(tmp_path, capsys):
    for seed, shift in ((0, 0.0), (1, 2.0)):
        for t, rows in _summaries(PAPER, shift).items():
            for v, summary in rows.items():
                d = tmp_path / t / v / f"seed_{seed}" / "test"
                d.mkdir(parents=True)
                (d / "metrics.json").write_text(json.dumps(summary))
    assert main(["table", str(tmp_path)]) == 0
    table = (tmp_path / "table.md").read_text()
    assert "Over training seeds 0, 1" in table and "| LSA | kvd (2 seeds) |" in table
    assert "## The paper's ordering claims" in table and "### Seed 1" in table
    assert "| LSA | kvd (n=20) |" in table  # the per-seed tables
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["seeds"] == [0, 1]
    kvd = data["over_seeds"]["LSA"]["kvd"]["metrics"]["episode_length"]
    assert kvd["mean"] == pytest.approx(9.2) and kvd["values"] == [8.2, 10.2]
    # --seeds picks some: one seed gives the per-episode table of that seed alone.
    assert main(["table", str(tmp_path), "--seeds", "1"]) == 0
    one = (tmp_path / "table.md").read_text()
    assert "Training seed 1." in one and "Over training seeds" not in one
    assert main(["table", str(tmp_path), "--seeds", "7"]) == 2
    assert "for seeds [7]" in capsys.readouterr().err
