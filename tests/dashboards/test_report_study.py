"""A study report: several sweeps on one page, each number beside the paper's published value (Table 1,
Tables 3 and 4 with a row per environment, Fig. 5 with a panel per environment, the emulator per
sweep), through `snnsweep report --study`."""
from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

import support.dashboards_data as data
from snnsweep import results
from snnsweep.dashboards import emulator, paper_values, stats, study, table1
from snnsweep.errors import UserError
from support.cli import run_cli
from support.dashboards_data import sql


@pytest.fixture(scope="module")
def members(db) -> study.StudyData:
    return study.load_study(db, "paper", [data.GRID, "td3-*"])


def test_members_resolve_names_and_patterns_in_order(members):
    assert list(members.sweeps["sweep"]) == [data.GRID, data.TD3, data.SHORT_TD3]
    assert set(members.trials["sweep"]) == {data.GRID, data.TD3, data.SHORT_TD3}
    assert set(members.trials.loc[members.trials["sweep"] == data.TD3, "kind"]) == {"td3"}
    with pytest.raises(UserError, match="no sweep named 'nope-\\*'"):
        study.resolve_members([data.GRID], ["nope-*"])
    with pytest.raises(UserError, match="at least one sweep"):
        study.resolve_members([data.GRID], [])


def test_paper_values_are_the_published_tables():
    # spot checks against the paper's Tables 1, 3 and 4 (every row is typed once, in paper_values.py)
    assert len(paper_values.TABLE1) == 8 and paper_values.table1(9, "two-neuron") == 52.07
    assert paper_values.table1(10, "one-neuron") == 43.49 and paper_values.table1(3, "one-neuron") == 12.46
    assert paper_values.table3_t("Hopper-v5") == -50.62 and paper_values.table3_t("Pendulum-v1") == -39.63
    assert paper_values.table4("HalfCheetah-v5") == (10.99, 6.87) and paper_values.table4("Ant-v5") == (6.77, 1.69)
    assert paper_values.env_name("Ant-v3") == "Ant" and paper_values.env_name("CartPole") == "CartPole"


def test_table1_beside_the_paper_with_the_difference(db, members):
    g = members.trials[members.trials["kind"] == "grid"]
    table = study.table1_vs_paper(g)
    col = {c: i for i, c in enumerate(table.columns)}
    assert table.columns[:2] == ["simulation time", "training timing"]  # the demo grid has both timings
    rows = {(int(r[0].text), r[1].text): r for r in table.rows}
    assert sorted({t for t, _ in rows}) == list(range(3, 11))  # the paper's simulation times, also where we ran none
    assert [int(r[0].text) for r in table.rows] == sorted(int(r[0].text) for r in table.rows)
    counts = sql(db, "SELECT sim_time, encoding, timing, SUM(CASE WHEN t.status = 'completed' AND solved THEN 1 "
                     "ELSE 0 END) AS solved, SUM(CASE WHEN t.status = 'failed' OR metric IS NOT NULL THEN 1 ELSE 0 "
                     "END) AS total FROM snn_trials t JOIN snn_sweeps s ON s.id = t.sweep_id WHERE s.name = :n "
                     "GROUP BY sim_time, encoding, timing", n=data.GRID)
    for r in counts:
        if not r.total:
            continue
        ours = 100.0 * r.solved / r.total
        paper = paper_values.table1(r.sim_time, r.encoding)
        row = rows[(r.sim_time, r.timing)]
        assert row[col[f"{r.encoding}: ours"]].text == f"{ours:.2f}%"
        assert f"sweep: {data.GRID}" in row[col[f"{r.encoding}: ours"]].title
        assert row[col[f"{r.encoding}: paper"]].text == f"{paper:.2f}%"
        d, lo, hi = table1.difference_ci(ours, r.total, paper, paper_values.TABLE1_GRID)
        assert row[col[f"{r.encoding}: Δ points [95% CI]"]].text == f"{d:+.2f} [{lo:+.1f}, {hi:+.1f}]"
    assert rows[(8, "reference")][col["one-neuron: ours"]].text == "not run"
    assert rows[(3, "chip")][col["combinations (paper)"]].text == paper_values.TABLE1_GRID_TEXT
    fig = study.table1_vs_paper_figure(g)
    paper_two = next(tr for tr in fig.data if tr.name == "paper · two-neuron")
    assert list(paper_two.y) == [paper_values.TABLE1[t]["two-neuron"] for t in range(3, 11)]
    assert paper_two.line.dash == "dash"


def test_table3_has_a_row_per_paper_environment(db, members):
    t = members.trials[members.trials["kind"] == "td3"]
    table = study.table3_vs_paper(t)
    by_paper = {r[1].text: r for r in table.rows}
    assert list(by_paper) == ["Ant-v3", "HalfCheetah-v3", "Hopper-v3", "Pendulum-v0"]
    assert by_paper["Ant-v3"][2].text == "not run"
    ours = next(r for r in stats.paired_training_ttest(t) if r.env_id == data.TD3_ENV)
    pend = by_paper["Pendulum-v0"]
    assert pend[0].text == data.TD3_ENV and pend[2].text == f"t = {ours.t:.2f}, p < 0.001"
    assert pend[4].text == "t = -39.63, p < 0.001" and pend[5].text == f"{ours.t + 39.63:+.2f}"
    hop = by_paper["Hopper-v3"]  # the smoke sweep: one pair, so no test, and it says why
    assert hop[0].text == data.SHORT_TD3_ENV and hop[2].text == "n/a" and "1 pair" in hop[2].title
    assert hop[5].text == "–"


def test_table4_beside_the_paper_per_variant(db, members):
    t = members.trials[members.trials["kind"] == "td3"]
    table = study.table4_vs_paper(t)
    col = {c: i for i, c in enumerate(table.columns)}
    pend = next(r for r in table.rows if r[1].text == "Pendulum-v0")
    rows = sql(db, "SELECT variant, AVG(firing_rate_l1) AS l1, AVG(firing_rate_l2) AS l2 FROM snn_trials t JOIN "
                   "snn_sweeps s ON s.id = t.sweep_id WHERE s.name = :n AND network = 'snn' GROUP BY variant",
               n=data.TD3)
    for r in rows:
        for layer, value, paper in (("hidden layer 1", r.l1, 3.12), ("hidden layer 2", r.l2, 12.86)):
            assert pend[col[f"{layer}: {r.variant}"]].text == f"{100 * value:.2f}% ({100 * value - paper:+.2f})"
            assert pend[col[f"{layer}: paper"]].text == f"{paper:.2f}%"
    assert len(table.rows) == 4


def test_fig5_has_a_panel_per_environment_with_the_right_curves(db, members):
    t = members.trials[members.trials["kind"] == "td3"]
    fig = study.td3.learning_curve_panels(t, study.study_envs(t))
    titles = [a.text for a in fig.layout.annotations]
    assert titles == [data.SHORT_TD3_ENV, data.TD3_ENV]  # the paper's order: Hopper before Pendulum
    # the Pendulum panel: evaluation curves, mean across seeds equal to the stored curves' mean
    rows = sql(db, "SELECT variant, extra FROM snn_trials t JOIN snn_sweeps s ON s.id = t.sweep_id WHERE "
                   "s.name = :n", n=data.TD3)
    curves = np.array([[p[1] for p in json.loads(r.extra)["eval_curve"]] for r in rows if r.variant == "snn-random"])
    mean = next(tr for tr in fig.data if tr.name == "snn-random" and tr.xaxis == "x2")
    assert list(mean.y) == pytest.approx(list(curves.mean(axis=0)))
    # the Hopper smoke sweep has no evaluation curve: its panel plots the training return, and says so
    assert "no evaluation curve" in fig.layout.xaxis.title.text
    assert sum(1 for tr in fig.data if tr.showlegend and tr.name in ("ann", "snn-uniform", "snn-random")) == 3


def test_emulator_table_per_sweep_equals_the_results_summary(db, members):
    scored = emulator.scored_trials(members.trials)
    table = emulator.emulator_table(scored)
    want = results.emulator_summary(results.load_trials(db, data.GRID))
    col = {c: i for i, c in enumerate(table.columns)}
    assert len(table.rows) == len(want) > 0 and "sweep" not in col  # one sweep scored: no sweep column
    got = {(r[col["T"]].text, r[col["encoding"]].text, r[col["training timing"]].text): r for r in table.rows}
    for r in want.itertuples():
        row = got[(str(int(r.sim_time)), r.encoding, r.timing)]
        assert row[col["retention (mean)"]].text == f"{r.retention_mean:.3f}"
        assert row[col["emulated return (mean)"]].text == f"{r.emulated_return:.2f}"
        assert row[col["SNN energy / inference (nJ, est.)"]].text == f"{r.energy_nj_est:.3g}"
    assert "paper" not in col and "no emulator or energy numbers" in table.note


def test_report_study_cli_writes_the_study_and_member_pages(db, tmp_path):
    out = tmp_path / "dash"
    run = run_cli("report", "--study", "paper", data.GRID, "td3-*", "--db", db, "--out", str(out), timeout=300)
    assert run.returncode == 0, run.stderr
    page = out / "studies" / "paper" / "index.html"
    assert str(page) in run.stdout
    html = page.read_text(encoding="utf-8")
    for needle in ("Table 1", "Table 3", "Table 4", "Fig. 5", "t = -39.63, p &lt; 0.001", "52.07%",
                   "Toward robust and scalable deep spiking reinforcement learning", '<script src="../../plotly.min.js">'):
        assert needle in html, needle
    for member in (data.GRID, data.TD3, data.SHORT_TD3):
        assert (out / member / "index.html").exists() and f'href="../../{member}/index.html"' in html
    assert 'href="studies/paper/index.html"' in (out / "index.html").read_text(encoding="utf-8")
    bad = run_cli("report", "--study", "x", "no-such-*", "--db", db, "--out", str(tmp_path / "bad"), timeout=120)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "no-such-*" in bad.stderr
    assert not (tmp_path / "bad").exists()
    bad_name = run_cli("report", "--study", "../x", data.GRID, "--db", db, "--out", str(tmp_path / "bad"), timeout=120)
    assert bad_name.returncode == 2 and "invalid sweep name" in bad_name.stderr
    assert not (tmp_path / "bad").exists()


def test_builders_take_plain_frames():
    """What docs/REPRODUCTION.md relies on: a hand-made frame is enough for the study's tables."""
    df = pd.DataFrame({"env_id": ["Ant-v5"] * 4, "status": ["completed"] * 4, "network": ["snn"] * 4,
                       "variant": ["snn-uniform", "snn-uniform", "snn-random", "snn-random"],
                       "returns": [[1, 2, 3], [2, 3, 4], [3, 5, 6], [4, 4, 8]], "trial_id": [1, 2, 3, 4],
                       "firing_rate_l1": [0.06, 0.07, 0.05, 0.05], "firing_rate_l2": [0.02, 0.02, 0.01, 0.01]})
    t3 = study.table3_vs_paper(df)
    ant = next(r for r in t3.rows if r[1].text == "Ant-v3")
    assert ant[2].text.startswith("t = ") and ant[4].text == "t = -36.39, p < 0.001"
    t4 = study.table4_vs_paper(df)
    ant4 = next(r for r in t4.rows if r[1].text == "Ant-v3")
    assert ant4[3].text == f"6.50% ({6.5 - 6.77:+.2f})"
