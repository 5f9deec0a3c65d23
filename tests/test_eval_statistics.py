"""evaluation.statistics: the lost / partial run policy, cells over repeats, averages over the
sequences every method completed, and the paired bootstrap of the anisotropic-vs-constant change
(closed forms and a coverage simulation with a known true change)."""
import numpy as np
import pytest

from momentba_plugin.evaluation.statistics import (annotate, bootstrap_change, covariance_changes, run_exclusion,
                                                   summarize)


def run(seq, cov, repeat, r_rel, t_rel, tracked=10, total=10, status="finished", frontend="ncc"):
    return {"sequence": f"/data/{seq}", "sequence_name": seq, "method": f"{frontend} {cov}", "frontend": frontend,
            "covariance": cov, "repeat": repeat, "seed": repeat, "status": status, "r_rel": r_rel, "t_rel": t_rel,
            "frames_tracked": tracked, "frames_total": total, "tracked_fraction": tracked / total}


@pytest.mark.parametrize("row, reason", [
    (run("A", "constant", 0, 0.1, 0.01), ""),
    (run("A", "constant", 0, 0.1, 0.01, tracked=9), ""),                      # exactly 90 %: counts
    (run("A", "constant", 0, 0.1, 0.01, tracked=8), "partial: tracked 8/10 frames (80 % < 90 %)"),
    (run("A", "constant", 0, None, None, tracked=1), "lost (tracked 1/10 frames, too few scored)"),
    (run("A", "constant", 0, 0.1, 0.01, status="interrupted"), "run interrupted"),
])
def test_run_exclusion(row, reason):
    assert run_exclusion(row, 0.9) == reason


def test_cells_and_average_over_common_sequences():
    rows = annotate([
        run("A", "constant", 0, 0.20, 0.02), run("A", "constant", 1, 0.40, 0.04),
        run("A", "anisotropic", 0, 0.10, 0.01), run("A", "anisotropic", 1, 0.30, 0.03),
        run("B", "constant", 0, 1.0, 0.1), run("B", "constant", 1, 1.0, 0.1),
        run("B", "anisotropic", 0, 0.5, 0.05), run("B", "anisotropic", 1, 0.9, 0.09, tracked=3),  # partial
    ], 0.9)
    s = summarize(rows)
    assert s.methods == ["ncc constant", "ncc anisotropic"] and s.sequences == ["A", "B"]
    a = s.cells["ncc constant", "A"]
    assert a.complete and a.mean["r_rel"] == pytest.approx(0.3) and a.std["r_rel"] == pytest.approx(0.2 / 2 ** 0.5)
    b = s.cells["ncc anisotropic", "B"]
    assert not b.complete and b.valid_runs == 1 and b.frames_tracked == 6.5
    assert b.mean["r_rel"] == pytest.approx(0.5) and b.std["r_rel"] is None   # the valid run only, not 0.7
    # B is incomplete for one method: every method's Avg is over A alone
    assert s.common == ["A"]
    assert s.average["ncc constant"]["r_rel"] == pytest.approx(0.3)
    assert s.average["ncc anisotropic"]["t_rel"] == pytest.approx(0.02)


def test_a_cell_with_no_valid_run_shows_its_scored_runs():
    rows = annotate([run("A", "constant", 0, 0.4, 0.04, tracked=2), run("A", "constant", 1, None, None, tracked=0)], 0.9)
    cell = summarize(rows).cells["ncc constant", "A"]
    assert cell.valid_runs == 0 and cell.mean["r_rel"] == pytest.approx(0.4)
    assert summarize(rows).common == [] and summarize(rows).average["ncc constant"]["r_rel"] is None


def test_bootstrap_closed_forms():
    same = bootstrap_change({"A": [(1.0, 0.8)] * 3, "B": [(10.0, 8.0)] * 2})
    assert same["change"] == pytest.approx(-0.2) and same["low"] == pytest.approx(-0.2) == same["high"]
    assert (same["sequences"], same["pairs"]) == (2, 5)
    assert same["per_sequence"]["B"] == {"change": pytest.approx(-0.2), "low": pytest.approx(-0.2),
                                         "high": pytest.approx(-0.2), "pairs": 2}
    # per sequence the mean of its pairs' relative changes; overall the mean over sequences
    c = bootstrap_change({"A": [(1.0, 0.5), (1.0, 0.7)], "B": [(2.0, 3.0)]})
    assert c["per_sequence"]["A"]["change"] == pytest.approx(-0.4) and c["change"] == pytest.approx(0.05)
    assert c["low"] >= -0.5 - 1e-12 and c["high"] <= 0.5 + 1e-12 and c["low"] < c["change"] < c["high"]
    assert bootstrap_change({"A": [(1.0, 0.5), (1.0, 0.7)]}, seed=3) == bootstrap_change({"A": [(1.0, 0.5), (1.0, 0.7)]}, seed=3)
    assert bootstrap_change({})["change"] is None


def test_pairing_removes_the_spread_between_sequences():
    """Sequences 100x apart in difficulty, treatment 20 % better with 1 % noise: the paired interval
    is tight around -20 % (an unpaired comparison of the means would be dominated by difficulty)."""
    rng = np.random.default_rng(5)
    pairs = {f"s{k}": [(b, 0.8 * b * (1 + rng.normal(0, 0.01))) for _ in range(3)]
             for k, b in enumerate(np.geomspace(0.01, 1.0, 6))}
    c = bootstrap_change(pairs, n_boot=4000)
    assert -0.22 < c["low"] < c["change"] < c["high"] < -0.18


def test_interval_covers_the_true_change():
    """Known truth: d = mu + a_seq + e_rep with a ~ N(0, 0.05), e ~ N(0, 0.03), 8 sequences x 3 repeats.
    Percentile intervals over 8 clusters run somewhat short of 95 %: 0.875-0.945 measured with 200
    experiments per seed for 5, 8 and 11 sequences."""
    rng = np.random.default_rng(11)
    mu, hits, n = -0.1, 0, 150
    for e in range(n):
        a = rng.normal(0, 0.05, 8)
        pairs = {f"s{s}": [(1.0, 1.0 + mu + a[s] + rng.normal(0, 0.03)) for _ in range(3)] for s in range(8)}
        c = bootstrap_change(pairs, n_boot=1000, seed=e)
        hits += c["low"] <= mu <= c["high"]
    assert 0.80 <= hits / n <= 0.99


def test_covariance_changes_pair_by_repeat_and_skip_invalid_pairs():
    rows = annotate([
        run("A", "constant", 0, 0.2, 0.02), run("A", "anisotropic", 0, 0.1, 0.01),
        run("A", "constant", 1, 0.4, 0.04), run("A", "anisotropic", 1, 0.1, 0.03),
        run("B", "constant", 0, 0.5, 0.05), run("B", "anisotropic", 0, 0.1, 0.01, tracked=2),  # partial: left out
        run("A", "octave", 0, 0.3, 0.03, frontend="orb"),                                     # no pair
    ], 0.9)
    changes = {c["statistic"]: c for c in covariance_changes(rows, n_boot=500)}
    assert set(changes) == {"t_rel", "r_rel"} and all(c["frontend"] == "ncc" for c in changes.values())
    r = changes["r_rel"]
    assert r["excluded_pairs"] == 1 and r["sequences"] == 1 and r["pairs"] == 2
    assert r["change"] == pytest.approx(((0.1 - 0.2) / 0.2 + (0.1 - 0.4) / 0.4) / 2)
    assert changes["t_rel"]["change"] == pytest.approx(((0.01 - 0.02) / 0.02 + (0.03 - 0.04) / 0.04) / 2)
