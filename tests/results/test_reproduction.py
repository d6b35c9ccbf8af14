"""docs/REPRODUCTION.md's numbers are the exports' numbers: regenerating its tables changes nothing."""
from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from snnsweep import reproduction
from snnsweep.dashboards import paper_values, stats

NONE = reproduction.Exports(pd.DataFrame(), pd.DataFrame())


def test_document_matches_the_exports():
    document = reproduction.DOC.read_text()
    exports = reproduction.load_exports()
    assert reproduction.fill(document, exports) == document, "run: python -m snnsweep.reproduction"
    for name in reproduction.BLOCKS:  # every generated table is in the document
        assert f"<!-- generated: {name} -->" in document


def _trial(t: int, encoding: str, solved: bool | None, metric: float | None, status: str = "completed") -> dict:
    return {"network": "snn", "status": status, "sim_time": t, "encoding": encoding, "timing": "reference",
            "solved": solved, "metric": metric, "env_steps": 1000, "emulator": None, "emulator_retention": None}


def test_table1_counts_the_plane_against_the_paper():
    trials = pd.DataFrame([
        _trial(3, "one-neuron", True, 196.0), _trial(3, "one-neuron", False, 40.0),
        _trial(3, "one-neuron", False, 20.0), _trial(3, "one-neuron", None, None, status="failed"),
        _trial(3, "two-neuron", True, 199.0),
    ])
    trials["solved"] = trials["solved"].astype("boolean")
    t1 = reproduction.table1(trials).set_index("encoding")
    one = t1.loc["one-neuron"]
    assert (one["trials"], one["solved"]) == (4, 1)  # a failed trial counts as not crossing, as in the paper's plane
    assert one["ours %"] == pytest.approx(25.0)
    assert one["paper %"] == paper_values.TABLE1[3]["one-neuron"]
    assert one["difference (points)"] == pytest.approx(25.0 - 12.46)
    # both shares carry one seed's noise: ours over its 4 points, the paper's over its 361
    sd = 100 * (0.25 * 0.75 / 4 + 0.1246 * 0.8754 / 361) ** 0.5
    assert one["gap (SDs)"] == pytest.approx((25.0 - 12.46) / sd)
    assert one["mean metric (Fig. 4)"] == pytest.approx((196 + 40 + 20) / 3)
    assert t1.loc["two-neuron", "ours %"] == pytest.approx(100.0)
    block = reproduction.table1_block(trials)
    assert f"| 3 | one-neuron | 4 | 1 | 25.00 | 12.46 | +12.54 | {(25.0 - 12.46) / sd:+.1f} | 85.3 |" in block
    assert "19 x 19" not in block  # no plane at step 0.05 given


def _fine_plane(t: int, encoding: str, solves) -> list[dict]:  # noqa: ANN001
    """A whole 21 x 21 plane (step 0.05) in which the points (a, t) with solves(a, t) cross 195 (k / 20 each)."""
    return [{**_trial(t, encoding, solves(a, k), 199.0 if solves(a, k) else 20.0), "alpha": a / 20, "beta": a / 20,
             "threshold": k / 20} for a in range(21) for k in range(21)]


def _paper_count_planes() -> pd.DataFrame:
    """Two finished T = 5 planes at step 0.05 whose candidate alpha 0.1-1 x threshold 0.1-1 holds exactly the
    paper's counts (73 and 174 of 361): the solving points fill that candidate from its corner alpha = 1,
    threshold = 1, the row and column the other candidates drop, so every other candidate holds fewer."""
    def solves(count):  # noqa: ANN001, ANN202
        inside = sorted(((a, k) for a in range(2, 21) for k in range(2, 21)), key=lambda p: (-p[0], -p[1]))
        chosen = set(inside[:count])
        return lambda a, k: (a, k) in chosen

    fine = pd.DataFrame(_fine_plane(5, "one-neuron", solves(73)) + _fine_plane(5, "two-neuron", solves(174)))
    fine["solved"] = fine["solved"].astype("boolean")
    return fine


def test_table1_beside_the_19_by_19_candidate_that_fits_the_paper_best():
    """Two finished planes at step 0.05 built so that the candidate alpha 0.1-1 x threshold 0.1-1 holds exactly
    the paper's counts (73 and 174 of 361, T = 5) and every other candidate fewer (their solving points lie in
    the rows alpha = 1 and columns threshold = 1 that the others drop): that candidate is the best fit, and
    Table 1 shows its shares beside the 11 x 11 plane's."""
    fine = _paper_count_planes()
    best = reproduction.best_candidate(fine)
    assert best == "19 x 19: alpha 0.1-1, threshold 0.1-1"
    t1 = reproduction.table1(reproduction.coarse(fine), fine).set_index("encoding")
    assert list(t1["trials"]) == [121, 121]
    assert t1.loc["one-neuron", "19 x 19 %"] == pytest.approx(100 * 73 / 361)
    assert t1.loc["two-neuron", "19 x 19 %"] == pytest.approx(100 * 174 / 361)
    assert abs(t1.loc["two-neuron", "19 x 19 gap (SDs)"]) < 0.01  # 174 / 361 = 48.199%: the paper's 48.19%
    assert t1.loc["two-neuron", "gap (SDs)"] < -1  # the 11 x 11 plane misses most of the solving corner
    assert "alpha 0.1-1, threshold 0.1-1" in reproduction.table1_block(reproduction.coarse(fine), fine)


def test_candidate_fit_tests_each_candidate_jointly_over_the_finished_planes():
    """The planes of the test above: the candidate that holds the paper's counts has gaps of zero at both planes
    (chi-square p = 1); a candidate that drops the solving row alpha = 1 falls short at both, its p is the
    chi-square tail of its squared gaps with two degrees of freedom, and it is ranked below."""
    fine = _paper_count_planes()
    fit = reproduction.candidate_fit(fine).set_index("candidate")
    assert len(fit) == 9
    assert fit.index[0] == "alpha 0.1-1, threshold 0.1-1"
    exact = fit.loc["alpha 0.1-1, threshold 0.1-1"]
    assert abs(exact["T = 5 two-neuron"]) < 0.01 and exact["planes within 2 SDs"] == "2 of 2"
    assert exact["p (chi-square)"] == pytest.approx(1.0, abs=1e-3)
    short = fit.loc["alpha 0-0.9, threshold 0.1-1"]  # loses the 19 points of alpha = 1 on each plane
    gaps = reproduction.fine_plane(fine).set_index(["plane", "encoding"])["gap (SDs)"]
    for encoding in ("one-neuron", "two-neuron"):
        gap = gaps["19 x 19: alpha 0-0.9, threshold 0.1-1", encoding]
        assert gap < 0 and short[f"T = 5 {encoding}"] == pytest.approx(gap)
    squares = short["T = 5 one-neuron"] ** 2 + short["T = 5 two-neuron"] ** 2
    assert short["sum of squared gaps"] == pytest.approx(squares)
    assert short["p (chi-square)"] == pytest.approx(math.exp(-squares / 2))  # chi-square, 2 dof: exp(-x / 2)
    assert list(fit["sum of squared gaps"]) == sorted(fit["sum of squared gaps"])
    block = reproduction.candidate_fit_block(reproduction.Exports(grid=pd.DataFrame(), td3=pd.DataFrame(), fine=fine))
    assert block.splitlines()[2].startswith("| alpha 0.1-1, threshold 0.1-1 |") and "| 2 of 2 | 0.0 | 1 |" in block


def test_fine_edges_count_the_solved_points_of_each_edge_row_and_column():
    """A plane whose solving points are the row alpha = 1 and the column threshold = 0.05: each edge counts its own
    (the corner they share in both), and a plane still training is left out."""
    fine = pd.DataFrame(_fine_plane(10, "two-neuron", lambda a, k: a == 20 or k == 1)
                        + [{**p, "status": "pending", "solved": None} for p in _fine_plane(9, "two-neuron", lambda a, k: True)])
    fine["solved"] = fine["solved"].astype("boolean")
    edges = reproduction.fine_edges(fine)
    assert list(edges["T"]) == [10]
    e = edges.iloc[0]
    assert (e["alpha 1"], e["threshold 0.05"]) == (21, 21)
    assert (e["alpha 0"], e["alpha 0.05"], e["threshold 0"], e["threshold 0.95"], e["threshold 1"]) == (1, 1, 1, 1, 1)
    block = reproduction.fine_edges_block(reproduction.Exports(grid=pd.DataFrame(), td3=pd.DataFrame(), fine=fine))
    assert "| 10 | two-neuron | 1 | 1 | 21 | 1 | 21 | 1 | 1 |" in block


def test_encoding_gain_is_two_neuron_minus_one_neuron_on_each_plane_beside_the_papers():
    """The paper-count planes (T = 5): on the best fit the gain is the paper's counts' (174 - 73 of 361), level
    with the paper's gain; the 21 x 21 plane's is the same points over 441; the candidates' range spans
    fine_plane's gains; a T with only one encoding finished has no row."""
    fine = _paper_count_planes()
    fine = pd.concat([fine, pd.DataFrame(_fine_plane(3, "one-neuron", lambda a, k: k < 10))], ignore_index=True)
    gain = reproduction.encoding_gain(fine)
    assert list(gain["T"]) == [5]
    g = gain.iloc[0]
    assert g["best fit"] == pytest.approx(100 * (174 - 73) / 361)
    assert g["21 x 21"] == pytest.approx(100 * (174 - 73) / 441)
    assert g["paper"] == pytest.approx(paper_values.table1(5, "two-neuron") - paper_values.table1(5, "one-neuron"))
    assert abs(g["best fit vs paper (SDs)"]) < 0.01
    shares = reproduction.fine_plane(fine).query("T == 5").pivot(index="plane", columns="encoding", values="ours %")
    gains = (shares["two-neuron"] - shares["one-neuron"])[lambda s: s.index.str.startswith("19 x 19")]
    assert g["19 x 19 candidates"] == f"{gains.min():+.1f} to {gains.max():+.1f}" and gains.min() < gains.max()
    block = reproduction.encoding_gain_block(reproduction.Exports(grid=pd.DataFrame(), td3=pd.DataFrame(), fine=fine))
    assert "best fit: alpha 0.1-1, threshold 0.1-1" in block

def test_coarse_keeps_the_points_at_step_0_1():
    fine = pd.DataFrame(_fine_plane(3, "one-neuron", lambda a, k: False))
    plane = reproduction.coarse(fine)
    assert len(plane) == 121
    assert sorted(set((plane["alpha"] * 10).round())) == list(range(11))


def test_table1_leaves_out_a_plane_still_training_and_progress_counts_it():
    """A resumed sweep's export holds planes half trained (grid order: one corner of the plane first):
    their share is not the paper's, so Table 1 and the claims wait for the whole plane."""
    trials = pd.DataFrame([
        _trial(3, "one-neuron", True, 196.0), _trial(3, "one-neuron", False, 40.0),
        _trial(10, "one-neuron", True, 199.0), _trial(10, "one-neuron", None, None, status="pending"),
    ])
    trials["solved"] = trials["solved"].astype("boolean")
    t1 = reproduction.table1(trials)
    assert list(zip(t1["T"], t1["encoding"])) == [(3, "one-neuron")]
    assert "| 10 | one-neuron | 2 | 1 | 0 |" in reproduction.progress_block(trials)
    claims = reproduction.claims_block(trials)
    assert "| one-neuron 43.49% at T = 10 |" not in claims and "T = 10:" not in claims


def test_fill_rewrites_only_the_generated_blocks():
    doc = "intro\n<!-- generated: table1 -->\nstale\n<!-- end: table1 -->\noutro\n"
    out = reproduction.fill(doc, NONE)
    assert out == "intro\n<!-- generated: table1 -->\nNo exported CartPole results yet.\n<!-- end: table1 -->\noutro\n"
    with pytest.raises(ValueError, match="unknown generated block"):
        reproduction.fill("<!-- generated: nope -->\nx\n<!-- end: nope -->", NONE)


def test_claims_say_yes_no_or_not_measured_from_the_data():
    rows = []
    for t, one_solved, two_solved in ((3, 1, 3), (5, 2, 1)):  # of 4 trials each: two-neuron above at T = 3 only
        rows += [_trial(t, "one-neuron", i < one_solved, 196.0 if i < one_solved else 50.0) for i in range(4)]
        rows += [_trial(t, "two-neuron", i < two_solved, 196.0 if i < two_solved else 50.0) for i in range(4)]
    trials = pd.DataFrame(rows)
    trials["solved"] = trials["solved"].astype("boolean")
    block = reproduction.claims_block(trials)
    lines = {line.split(" | ")[0].lstrip("| "): line for line in block.splitlines()[2:]}
    assert lines["one-neuron: the share crossing 195 rises with T (12.46% at T = 3 to 43.49% at T = 10)"].endswith(
        "| T = 3: 25.00%, T = 5: 50.00% | yes |")
    assert lines["two-neuron above one-neuron at every T"].endswith("| no |")
    # four points per plane: our shares' noise is large, and the verdict says so in combined SDs
    assert lines["two-neuron 30.74% at T = 3"].endswith("| 75.00% | no: +44.3 points (+2.0 SDs) |")
    assert lines["one-neuron 20.22% at T = 5"].endswith("| 50.00% | yes: +29.8 points (+1.2 SDs) |")
    assert lines["two-neuron at T = 5 above one-neuron at T = 10"].endswith("| n/a | not measured yet |")
    assert lines["two-neuron: higher at T = 10 than at T = 3 (30.74% to 48.47%)"].endswith("| n/a | not measured yet |")
    ten = pd.DataFrame([_trial(10, enc, i < 2, 196.0 if i < 2 else 50.0) for enc in ("one-neuron", "two-neuron") for i in range(4)])
    ten["solved"] = ten["solved"].astype("boolean")
    lines = {line.split(" | ")[0].lstrip("| "): line
             for line in reproduction.claims_block(pd.concat([trials, ten], ignore_index=True)).splitlines()[2:]}
    assert lines["two-neuron: higher at T = 10 than at T = 3 (30.74% to 48.47%)"].endswith(
        "| T = 3: 75.00%, T = 10: 50.00% | no |")
    assert lines["two-neuron 48.47% at T = 10"].endswith("| 50.00% | yes: +1.5 points (+0.1 SDs) |")
    assert lines["two-neuron at T = 5 above one-neuron at T = 10"].endswith("| 25.00% vs 50.00% | no |")


def test_claims_of_all_sixteen_planes_the_best_cell_and_the_rise_at_t10():
    """Sixteen planes of 20 points: one-neuron rising by one point a T, then by six at T = 10; two-neuron best
    at T = 9. Then the best cell moved to T = 8 and the largest one-neuron step to T = 6."""
    def claims(one: list[int], two: list[int]) -> dict[str, str]:
        rows = [_trial(t, enc, i < n, 196.0 if i < n else 50.0)
                for enc, counts in (("one-neuron", one), ("two-neuron", two))
                for t, n in zip(range(3, 11), counts) for i in range(20)]
        trials = pd.DataFrame(rows)
        trials["solved"] = trials["solved"].astype("boolean")
        block = reproduction.claims_block(trials)
        return {line.split(" | ")[0].lstrip("| "): line for line in block.splitlines()[2:]}

    lines = claims([2, 3, 4, 5, 6, 7, 8, 14], [5, 6, 7, 8, 9, 10, 16, 12])
    best = lines["the best cell of Table 1: two-neuron at T = 9 (52.07%)"]
    assert best.endswith("| two-neuron at T = 9 (80.00%); two-neuron at T = 9: 80.00% | yes |")
    rise = lines["one-neuron: the large rise comes only at T = 10 (+15.79 points from T = 9; at most +4.71 before)"]
    assert rise.endswith("T = 9: +5.00, T = 10: +30.00 | yes |")
    assert lines["one-neuron: the share crossing 195 rises with T (12.46% at T = 3 to 43.49% at T = 10)"].endswith("| yes |")
    lines = claims([2, 3, 4, 12, 6, 7, 8, 14], [5, 6, 7, 8, 9, 17, 16, 12])
    assert lines["the best cell of Table 1: two-neuron at T = 9 (52.07%)"].endswith(
        "| two-neuron at T = 8 (85.00%); two-neuron at T = 9: 80.00% | no |")
    assert lines["one-neuron: the large rise comes only at T = 10 (+15.79 points from T = 9; at most +4.71 before)"
                 ].endswith("| no |")  # T = 6: +40 points, T = 10: +30


def _td3(variant: str, seed: int, metric: float, curve: list[float], l1: float = 0.05, l2: float = 0.1) -> dict:
    return {"env_id": "Pendulum-v1", "variant": variant, "network": "ann" if variant == "ann" else "snn",
            "seed": seed, "status": "completed", "metric": metric, "budget": 1000 * len(curve),
            "extra": {"eval_curve": [[1000 * (k + 1), v] for k, v in enumerate(curve)]},
            "returns": [metric - 10.0 * k + (k % 2) * len(variant) for k in range(4)], "firing_rate_l1": l1, "firing_rate_l2": l2,
            "trial_id": seed, "emulator": None, "emulator_retention": None}


def test_plateau_is_where_the_mean_curve_stays_near_its_final_level():
    steps = np.array([1, 2, 3, 4, 5, 6, 7], float)
    # gain from -1300 to -150 (final: mean of the last three); the floor is 10% of 1150 below -150
    curve = np.array([-1300, -900, -300, -200, -150, -140, -160], float)
    assert reproduction.plateau_step(steps, curve) == 4.0  # -300 lies below the floor, -150 - 115 = -265
    curve[2] = -250  # now within the band from step 3 on
    assert reproduction.plateau_step(steps, curve) == 3.0
    curve[5] = -400  # a late dip moves the plateau after it
    assert reproduction.plateau_step(steps, curve) == 7.0
    assert reproduction.plateau_step(steps[:3], curve[:3]) is None


def test_seed_paired_test_pairs_final_evaluations_by_seed():
    uniform = [-300.0, -250.0, -400.0, -200.0, -350.0]
    random = [-200.0, -240.0, -300.0, -150.0, -330.0]
    rows = [_td3("snn-uniform", k, v, [v]) for k, v in enumerate(uniform)]
    rows += [_td3("snn-random", k, v, [v]) for k, v in enumerate(random)]
    rows.append(_td3("snn-random", 9, 0.0, [0.0]))  # a seed without a partner is left out
    (r,) = stats.paired_seed_test(pd.DataFrame(rows))
    diff = np.subtract(uniform, random)
    assert r.n_pairs == 5
    assert r.mean_diff == pytest.approx(diff.mean())
    assert r.d_z == pytest.approx(diff.mean() / diff.std(ddof=1))
    assert r.t == pytest.approx(diff.mean() / (diff.std(ddof=1) / np.sqrt(5)))
    assert r.wilcoxon_p == pytest.approx(0.0625)  # all five differences negative: the smallest exact p with 5 pairs


def test_td3_blocks_come_from_the_trials():
    rows = [_td3("ann", k, -150.0 - k, [-1200.0, -400.0, -160.0, -150.0, -150.0 - k]) for k in range(2)]
    rows += [_td3("snn-uniform", k, -300.0 - 10 * k, [-1200.0, -800.0, -500.0, -300.0], l1=0.02, l2=0.2)
             for k in range(2)]
    rows += [_td3("snn-random", k, -250.0 - 20 * k, [-1200.0, -700.0, -400.0, -250.0]) for k in range(2)]
    exports = reproduction.Exports(pd.DataFrame(), pd.DataFrame(rows))
    runs = reproduction.td3_runs(exports.td3).set_index("variant")
    assert runs.loc["ann", "final evaluation (mean)"] == pytest.approx(-150.5)
    assert runs.loc["ann", "plateau from step"] == 3000.0
    assert runs.loc["snn-uniform", "worst seed"] == -310.0
    t4 = reproduction.table4_block(exports)
    assert "| Pendulum-v1 | snn-uniform | 2 | 2.00 | 3.12 | 20.00 | 12.86 |" in t4
    t3 = reproduction.table3_block(exports)
    assert "2 seeds" in t3 and "-305.0 vs -260.0" in t3
    assert reproduction.td3_runs_block(reproduction.Exports(pd.DataFrame(), pd.DataFrame())) == reproduction.NO_TD3


def test_learning_rule_pairs_the_same_points_of_both_rules():
    def point(a: float, solved: bool, metric: float, to_solve: int | None) -> dict:
        return {"alpha": a, "threshold": 0.5, "sim_time": 5, "encoding": "two-neuron", "status": "completed",
                "solved": solved, "metric": metric, "episodes_to_solve": to_solve}

    published = pd.DataFrame([point(0.1, True, 196, 400), point(0.2, True, 197, 600), point(0.3, False, 50, None),
                              point(0.9, True, 199, 100)])  # 0.9: not in the slice, left out
    boot = pd.DataFrame([point(0.1, True, 198, 300), point(0.2, False, 120, None), point(0.3, True, 195, 800)])
    table, paired = reproduction.learning_rule(published, boot)
    assert table["points"].tolist() == [3, 3] and table["solved"].tolist() == [2, 2]
    assert table["episodes to solve (median, solved points)"].tolist() == [500.0, 550.0]
    assert paired == {"pairs": 3, "both": 1, "only_published": 1, "only_bootstrap": 1, "mcnemar_p": 1.0,
                      "both_faster_median": 100.0, "both_faster_count": 1}  # point 0.1: 400 -> 300 episodes
    exports = reproduction.Exports(pd.DataFrame(), pd.DataFrame(), boot, old=published)
    assert "only with the published rule 1, only when bootstrapping 1" in reproduction.learning_rule_block(exports)


def test_the_fine_plane_holds_the_coarse_plane_and_every_19_by_19_candidate():
    """A whole 21 x 21 plane (step 0.05) in which exactly the points with alpha <= 0.5 and threshold >= 0.5
    solve: each subset's count follows from which of its values it keeps, and the gap to the paper is in
    combined standard deviations of both shares."""
    k = range(21)
    trials = pd.DataFrame([{**_trial(5, "two-neuron", a <= 10 and t >= 10, 199.0 if a <= 10 and t >= 10 else 20.0),
                            "alpha": a / 20, "beta": a / 20, "threshold": t / 20} for a in k for t in k])
    trials["solved"] = trials["solved"].astype("boolean")
    table = reproduction.fine_plane(trials).set_index("plane")
    assert list(table["points"]) == [441, 121] + [361] * 9
    assert table.loc["21 x 21 (step 0.05)", "solved"] == 11 * 11
    assert table.loc["11 x 11 (step 0.1)", "solved"] == 6 * 6
    # alpha 0.05..0.95 keeps alpha 0.05..0.5 (10 values); threshold 0..0.9 keeps 0.5..0.9 (9 values)
    assert table.loc["19 x 19: alpha 0.05-0.95, threshold 0-0.9", "solved"] == 10 * 9
    assert table.loc["19 x 19: alpha 0-0.9, threshold 0.1-1", "solved"] == 11 * 11
    row = table.loc["19 x 19: alpha 0.1-1, threshold 0.05-0.95"]
    paper = paper_values.TABLE1[5]["two-neuron"]
    p, q = 9 * 10 / 361, paper / 100
    assert row["solved"] == 9 * 10 and row["paper count"] == 174  # 48.19% = 174 / 361
    assert row["combined SD (points)"] == pytest.approx(100 * (p * (1 - p) / 361 + q * (1 - q) / 361) ** 0.5)
    assert row["gap (SDs)"] == pytest.approx((100 * p - paper) / row["combined SD (points)"])
    pending = trials.assign(status=["pending"] + ["completed"] * 440)
    assert reproduction.fine_plane(pending).empty  # a plane still training has no share yet


def test_old_exports_pair_with_the_same_points_of_the_fine_plane():
    """Points pair by (alpha, threshold, T, encoding) whatever float spelling the two planes' values have;
    a point finished on one side only is left out."""
    def point(a: int, t: int, solved: bool, metric: float, step: float, status: str = "completed") -> dict:
        return {**_trial(5, "two-neuron", solved, metric, status), "alpha": a * step, "threshold": t * step}

    old = pd.DataFrame([point(3, 1, True, 196.0, 0.1), point(7, 2, False, 50.0, 0.1), point(1, 1, False, 20.0, 0.1),
                        point(9, 9, True, 199.0, 0.1)])
    fine = pd.DataFrame([point(6, 2, True, 198.0, 0.05), point(14, 4, True, 197.0, 0.05), point(2, 2, False, 24.0, 0.05),
                         point(18, 18, True, 150.0, 0.05, status="pending"), point(1, 1, True, 199.0, 0.05)])
    for t in (old, fine):
        t["solved"] = t["solved"].astype("boolean")
    r = reproduction.paired_points(old, fine)
    assert r["pairs"] == 3 and r["planes"] == {(5, "two-neuron"): 3}
    assert (r["solved_a"], r["solved_b"], r["only_a"], r["only_b"]) == (1, 2, 0, 1)
    diffs = np.array([198.0 - 196.0, 197.0 - 50.0, 24.0 - 20.0])
    assert r["diff_mean"] == pytest.approx(diffs.mean())
    assert r["diff_half"] == pytest.approx(1.96 * diffs.std(ddof=1) / 3 ** 0.5)
    assert r["mcnemar_p"] == pytest.approx(1.0)
    assert "3 points finished in both (T = 5 two-neuron: 3)" in reproduction.old_vs_new_block(
        reproduction.Exports(grid=fine, td3=pd.DataFrame(), old=old))


def test_the_second_fine_run_pairs_its_0_1_points_with_the_11_by_11_run():
    """Only the second step-0.05 run's points on the 0.1 lattice pair with the 11 x 11 grid (the first run's
    are that grid at T = 3 and 5); identical metrics are counted, so a run on the same instruction set shows."""
    grid = pd.DataFrame([{**_trial(10, "one-neuron", m >= 195, m), "alpha": a / 10, "threshold": k / 10}
                         for a, k, m in ((0, 0, 130.2), (1, 0, 196.0), (2, 4, 40.0))])
    rest = pd.DataFrame([{**_trial(10, "one-neuron", m >= 195, m), "alpha": a / 20, "threshold": k / 20,
                          "sweep": reproduction.FINE_REST_SWEEP}
                         for a, k, m in ((0, 0, 112.2), (2, 0, 196.0), (4, 8, 199.0), (3, 8, 199.0))])
    first = pd.DataFrame([{**_trial(10, "one-neuron", True, 199.0), "alpha": 0.0, "threshold": 0.0,
                           "sweep": reproduction.FINE_SWEEP}])  # the first run's points never pair here
    for t in (grid, rest):
        t["solved"] = t["solved"].astype("boolean")
    block = reproduction.other_processor_block(
        reproduction.Exports(grid=grid, td3=pd.DataFrame(), fine=pd.concat([rest, first], ignore_index=True)))
    assert block.startswith("3 points finished in both (T = 10 one-neuron: 3); the same metric to the last digit "
                            "at 1 of them. Solved by the 11 x 11 run 1, by the step-0.05 run 2;")
    diffs = np.array([112.2 - 130.2, 0.0, 199.0 - 40.0])
    assert f"{diffs.mean():+.1f} [" in block and f"deviation is {diffs.std(ddof=1):.1f})" in block


def test_the_published_code_pairs_with_our_points_of_the_same_plane():
    """The published code's sampled points pair with ours by point (the step-0.05 plane where it is there, else the
    11 x 11 grid); a point it has not finished is counted as planned, not paired."""
    def point(t: int, a: int, k: int, solved: bool, metric: float, status: str = "completed") -> dict:
        return {**_trial(t, "two-neuron", solved, metric, status), "alpha": a / 20, "threshold": k / 20}

    fine = pd.DataFrame([point(5, 3, 4, True, 199.0), point(5, 10, 10, False, 60.0), point(5, 7, 1, True, 196.0),
                         point(5, 2, 2, False, 30.0)])
    grid = pd.DataFrame([point(7, 4, 4, True, 198.0), point(5, 10, 10, True, 199.0)])  # T = 5 comes from `fine`
    theirs = pd.DataFrame([point(5, 3, 4, True, 197.0), point(5, 10, 10, True, 195.5), point(5, 7, 1, False, 100.0),
                           point(5, 2, 2, False, 10.0), point(5, 19, 19, False, 0.0, status="pending"),
                           point(7, 4, 4, False, 50.0)])
    for t in (fine, grid, theirs):
        t["solved"] = t["solved"].astype("boolean")
    # its own figure: 195.2 at the first point (partial windows), 190.0 at the second (ours 195.5)
    theirs["extra"] = [{"published_best_average": v} for v in (195.2, 190.0, 100.0, 10.0, 0.0, 50.0)]
    table = reproduction.published_code(reproduction.Exports(grid=grid, td3=pd.DataFrame(), fine=fine,
                                                             published=theirs)).set_index("T")
    five = table.loc[5]
    assert (five["points finished"], five["of planned"]) == (4, 5)
    assert (five["published solved"], five["ours solved"], five["only published"], five["only ours"]) == (2, 2, 1, 1)
    assert five["by its own figure"] == 1
    assert five["published %"] == pytest.approx(50.0) and five["McNemar p"] == pytest.approx(1.0)
    paper = paper_values.TABLE1[5]["two-neuron"]
    assert five["published vs paper (SDs)"] == pytest.approx((50.0 - paper) / reproduction.combined_sd(50.0, 4, paper))
    diffs = np.array([199.0 - 197.0, 60.0 - 195.5, 196.0 - 100.0, 30.0 - 10.0])
    half = 1.96 * diffs.std(ddof=1) / 2
    assert five["metric, ours minus published"] == f"{diffs.mean():+.1f} [{diffs.mean() - half:+.1f}, {diffs.mean() + half:+.1f}]"
    seven = table.loc[7]  # from the 11 x 11 grid
    assert (seven["points finished"], seven["published solved"], seven["only ours"]) == (1, 0, 1)
    assert "No point of the published code" in reproduction.published_code_block(NONE)


def test_the_start_state_slice_pairs_with_the_same_points_of_the_torch_path_run():
    def point(a: int, solved: bool, metric: float) -> dict:
        return {**_trial(5, "one-neuron", solved, metric), "alpha": a / 10, "threshold": 0.5}

    new_start = pd.DataFrame([point(1, False, 20.0), point(2, True, 199.0), point(3, False, 90.0), point(4, False, 30.0)])
    fixed = pd.DataFrame([point(1, True, 196.0), point(2, True, 198.0), point(3, True, 197.0)])  # alpha 0.4 not trained
    for t in (new_start, fixed):
        t["solved"] = t["solved"].astype("boolean")
    row = reproduction.start_state(reproduction.Exports(grid=pd.DataFrame(), td3=pd.DataFrame(), old=new_start,
                                                        fixed_start=fixed)).iloc[0]
    assert (row["points"], row["solved, new start every episode"], row["solved, one fixed start"]) == (3, 1, 3)
    assert (row["only new start"], row["only fixed start"]) == (0, 2) and row["change (points)"] == pytest.approx(200 / 3)
    assert row["mean metric, new start"] == pytest.approx((20 + 199 + 90) / 3)
    assert row["mean metric, fixed start"] == pytest.approx((196 + 198 + 197) / 3)
    assert row["McNemar p"] == pytest.approx(0.5)  # two discordant points, both one way
    assert row["paper %"] == paper_values.TABLE1[5]["one-neuron"]


def test_the_paired_figure_puts_each_point_in_the_group_of_who_solved_it():
    from snnsweep.dashboards.grid import paired_metric_figure

    def point(a: int, solved: bool, metric: float) -> dict:
        return {**_trial(5, "two-neuron", solved, metric), "alpha": a / 20, "threshold": 0.5}

    theirs = pd.DataFrame([point(1, True, 197.0), point(2, False, 60.0), point(3, True, 196.0), point(4, False, 10.0)])
    ours = pd.DataFrame([point(1, True, 199.0), point(2, True, 198.0), point(3, False, 150.0), point(4, False, 30.0)])
    for t in (theirs, ours):
        t["solved"] = t["solved"].astype("boolean")
    fig = paired_metric_figure(reproduction.paired_points(theirs, ours)["rows"], "published", "ours", "t", 195.0)
    groups = {tr.name: (list(tr.x), list(tr.y)) for tr in fig.data if tr.mode == "markers"}
    assert groups == {"solved by both (1)": ([197.0], [199.0]), "solved only by published (1)": ([196.0], [150.0]),
                      "solved only by ours (1)": ([60.0], [198.0]), "solved by neither (1)": ([10.0], [30.0])}
    assert paired_metric_figure(pd.DataFrame(), "a", "b", "t") is None
