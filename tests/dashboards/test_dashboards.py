"""Dashboards: figure values equal the database's, the paper's tables against hand-computed values,
the site writer (atomic files, name validation, plotly.js once), the CLI and the loopback server."""
from __future__ import annotations

import json
import os
import threading
import urllib.request
import zlib
from pathlib import Path

import numpy as np
import pandas as pd
import plotly.offline
import pytest
from scipy import stats as sps

import support.dashboards_data as data
from snnsweep import files, results
from snnsweep.dashboards import emulator, grid, optuna_figs, page, site, stats, table1, td3
from snnsweep.dashboards.serve import make_server
from snnsweep.errors import UserError
from support.cli import run_cli
from support.dashboards_data import sql


def trials_of(url: str, sweep: str) -> pd.DataFrame:
    return results.load_trials(url, sweep)


# --- grid sweeps: Fig. 3, Fig. 4, Table 1, heatmaps --------------------------------------------

def test_reward_surfaces_hold_the_database_metrics(db):
    t = trials_of(db, data.GRID)
    fig = grid.reward_surfaces(t[t["timing"] == "reference"])
    rows = sql(db, "SELECT sim_time, encoding, alpha, threshold, metric FROM snn_trials t JOIN snn_sweeps s "
                   "ON s.id = t.sweep_id WHERE s.name = :n AND timing = 'reference'", n=data.GRID)
    expected = {(r.sim_time, r.encoding, r.alpha, r.threshold): r.metric for r in rows}
    # a complete plane is a surface, one with failed or pending cells a mesh through its measured cells
    planes = [tr for tr in fig.data if tr.type in ("surface", "mesh3d")]
    assert len(planes) == len(data.GRID_TIMES) * 2  # one per simulation time and encoding
    assert {tr.type for tr in planes} == {"surface", "mesh3d"}  # the fixture has both kinds
    checked = 0
    for tr in planes:
        T, enc = tr.name.split(" · ")
        T = int(T.removeprefix("T="))
        if tr.type == "mesh3d":
            for x, y, z in zip(tr.x, tr.y, tr.z):
                assert z == pytest.approx(expected[(T, enc, x, y)])
                checked += 1
            assert len(tr.x) == sum(1 for (t_, e, _, _), m in expected.items() if (t_, e) == (T, enc) and m is not None)
            continue
        assert list(tr.x) == data.GRID_ALPHAS and list(tr.y) == data.GRID_THRESHOLDS
        for i, th in enumerate(tr.y):
            for j, a in enumerate(tr.x):
                assert tr.z[i][j] == pytest.approx(expected[(T, enc, a, th)])
                assert f"α = β = {a:g}, θ = {th:g}" in tr.text[i][j]
                checked += 1
    assert checked > 40
    # the slider shows one simulation time at a time, both encodings side by side
    steps = fig.layout.sliders[0].steps
    assert [s.label for s in steps] == [f"T={t}" for t in data.GRID_TIMES]
    vis = steps[1].args[0]["visible"]
    assert {tr.meta for tr, v in zip(fig.data, vis) if v} == {"T=5 · one-neuron", "T=5 · two-neuron"}
    assert not any(v for tr, v in zip(fig.data, vis) if not tr.meta.startswith("T=5 "))
    points = next(tr for tr in fig.data if tr.name == "T=5 · one-neuron points")
    for x, y, z in zip(points.x, points.y, points.z):
        assert z == pytest.approx(expected[(5, "one-neuron", x, y)])
    assert fig.layout.scene.xaxis.title.text and "threshold" in fig.layout.scene.yaxis.title.text


def test_one_dimensional_slice_is_drawn_as_points():
    df = pd.DataFrame({"alpha": [0.5, 1.0], "beta": [0.5, 1.0], "threshold": [0.5, 0.5], "sim_time": [3, 3],
                       "encoding": ["one-neuron"] * 2, "status": ["completed"] * 2, "metric": [20.0, 30.0],
                       "solved": [False, False], "episodes_to_solve": [None, None],
                       "firing_rate_l1": [0.1, 0.2], "firing_rate_l2": [0.1, 0.1]})
    fig = grid.reward_surfaces(df)
    assert [tr.type for tr in fig.data] == ["scatter3d"]
    assert list(fig.data[0].z) == [20.0, 30.0]


def test_mean_reward_vs_sim_time_equals_sql_average(db):
    t = trials_of(db, data.GRID)
    fig = grid.mean_reward_vs_sim_time(t, ["encoding", "timing"])
    rows = sql(db, "SELECT sim_time, encoding, timing, AVG(metric) AS m, COUNT(*) AS n FROM snn_trials t WHERE "
                   "t.sweep_id = (SELECT id FROM snn_sweeps WHERE name = :n) AND metric IS NOT NULL AND status IN "
                   "('completed', 'failed') GROUP BY sim_time, encoding, timing", n=data.GRID)
    means = [tr for tr in fig.data if tr.name.endswith(": mean")]
    assert len(means) == 4 and len(fig.data) == 8  # a line and its percentile band per series
    for r in rows:
        tr = next(tr for tr in fig.data if tr.name == f"{r.encoding} · {r.timing}: mean")
        k = list(tr.x).index(r.sim_time)
        assert tr.y[k] == pytest.approx(r.m)
        assert tr.customdata[k][2] == r.n
        metrics = [m for (m,) in sql(db, "SELECT metric FROM snn_trials t WHERE t.sweep_id = (SELECT id FROM "
                                         "snn_sweeps WHERE name = :n) AND metric IS NOT NULL AND status IN "
                                         "('completed', 'failed') AND sim_time = :t AND encoding = :e AND timing = :m",
                                         n=data.GRID, t=r.sim_time, e=r.encoding, m=r.timing)]
        assert tr.customdata[k][:2] == pytest.approx(np.percentile(metrics, [25, 75]))
    assert "simulation time" in fig.layout.xaxis.title.text


def hand_frame() -> pd.DataFrame:
    """Six trials at T=3 and four at T=5 with known outcomes."""
    rows = [
        # T=3 one-neuron: 1 solved of 3 finished (a failure counts as not solved; pending left out)
        (3, "one-neuron", "completed", True, 199.0), (3, "one-neuron", "completed", False, 50.0),
        (3, "one-neuron", "failed", None, None), (3, "one-neuron", "pending", None, None),
        # T=3 two-neuron: 1 of 2
        (3, "two-neuron", "completed", True, 196.0), (3, "two-neuron", "completed", False, 100.0),
        # T=5 one-neuron: 2 of 2 (best of its column); T=5 two-neuron: 0 of 2
        (5, "one-neuron", "completed", True, 200.0), (5, "one-neuron", "completed", True, 197.0),
        (5, "two-neuron", "completed", False, 30.0), (5, "two-neuron", "running", None, None),
        (5, "two-neuron", "completed", False, 10.0),
    ]
    df = pd.DataFrame(rows, columns=["sim_time", "encoding", "status", "solved", "metric"])
    df["timing"] = "reference"
    return df


def test_crossing_table_matches_hand_counts():
    c = stats.crossing_counts(hand_frame(), ["encoding"]).set_index(["sim_time", "series"])
    assert c.loc[(3, "one-neuron"), ["solved", "total"]].tolist() == [1, 3]
    assert c.loc[(3, "two-neuron"), ["solved", "total"]].tolist() == [1, 2]
    assert c.loc[(5, "one-neuron"), ["solved", "total"]].tolist() == [2, 2]
    assert c.loc[(5, "two-neuron"), ["solved", "total"]].tolist() == [0, 2]
    assert c.loc[(3, "one-neuron"), "percent"] == pytest.approx(100 / 3)
    table = table1.table1_vs_paper(hand_frame().assign(env_id="CartPole-v0"), all_times=False)
    assert table.columns[:7] == ["simulation time", "one-neuron: ours", "one-neuron: paper",
                                 "one-neuron: Δ points [95% CI]", "two-neuron: ours", "two-neuron: paper",
                                 "two-neuron: Δ points [95% CI]"]
    cells = [[(cell.text, cell.best) for cell in (row[0], row[1], row[4])] for row in table.rows]
    assert cells == [
        [("3", False), ("33.33%", False), ("50.00%", True)],   # two-neuron's best is T=3
        [("5", False), ("100.00%", True), ("0.00%", False)],
    ]
    d, lo, hi = table1.difference_ci(100 / 3, 3, 12.46, 361)  # Wald: both shares binomial samples of their grids
    half = 1.959964 * 100 * ((1 / 3) * (2 / 3) / 3 + 0.1246 * 0.8754 / 361) ** 0.5
    assert (d, lo, hi) == pytest.approx((100 / 3 - 12.46, 100 / 3 - 12.46 - half, 100 / 3 - 12.46 + half))
    assert table.rows[0][3].text == f"{d:+.2f} [{lo:+.1f}, {hi:+.1f}]" and table.rows[0][2].text == "12.46%"
    html = page.table_html(table)
    assert '<td class="num best" title="2 of 2 finished combinations solved"><b>100.00%</b></td>' in html
    assert "reward ≥ 195" in table.note


def test_crossing_table_equals_sql_counts(db):
    t = trials_of(db, data.GRID)
    c = stats.crossing_counts(t, ["encoding", "timing"]).set_index(["sim_time", "series"])
    rows = sql(db, "SELECT sim_time, encoding, timing, SUM(CASE WHEN t.status = 'completed' AND solved THEN 1 ELSE 0 END)"
                   " AS solved, COUNT(*) AS total FROM snn_trials t JOIN snn_sweeps s ON s.id = t.sweep_id WHERE "
                   "s.name = :n AND t.status IN ('completed', 'failed') GROUP BY sim_time, encoding, timing", n=data.GRID)
    assert len(rows) == len(c) == 12
    for r in rows:
        got = c.loc[(r.sim_time, f"{r.encoding} · {r.timing}")]
        assert (got["solved"], got["total"]) == (r.solved, r.total)
    assert 0 < c["solved"].sum() < c["total"].sum()  # the fixture has both outcomes


def test_heatmaps_hold_metric_speed_and_firing_rate(db):
    t = trials_of(db, data.GRID)
    ref = t[t["timing"] == "reference"]
    for value, col, scale in (("metric", "metric", 1.0), ("episodes_to_solve", "episodes_to_solve", 1.0)):
        fig = grid.metric_heatmaps(ref, value)
        tr = next(tr for tr in fig.data if tr.name == "T=7 · two-neuron")
        want = ref[(ref["sim_time"] == 7) & (ref["encoding"] == "two-neuron")]
        for _, r in want.iterrows():
            z = tr.z[list(tr.y).index(r["threshold"])][list(tr.x).index(r["alpha"])]
            v = r[col]
            assert (np.isnan(z) if pd.isna(v) else z == pytest.approx(float(v) * scale))
    fig = grid.metric_heatmaps(ref, "firing_rate")
    r = ref[ref["metric"].notna()].iloc[0]
    tr = next(tr for tr in fig.data if tr.name == f"T={r['sim_time']} · {r['encoding']}")
    z = tr.z[list(tr.y).index(r["threshold"])][list(tr.x).index(r["alpha"])]
    assert z == pytest.approx(100 * (r["firing_rate_l1"] + r["firing_rate_l2"]) / 2)


def test_top_table_is_sorted_by_metric(db):
    t = trials_of(db, data.GRID)
    table = grid.top_table(t, 5)
    best = sql(db, "SELECT t.id, metric FROM snn_trials t WHERE t.sweep_id = (SELECT id FROM snn_sweeps WHERE name = :n) "
                   "AND status = 'completed' ORDER BY metric DESC LIMIT 5", n=data.GRID)
    col = table.columns.index("reward")
    assert [float(r[col].text) for r in table.rows] == pytest.approx([round(b.metric, 2) for b in best], abs=0.006)


# --- TD3: Fig. 5, Table 3, Table 4, Fig. 6 -------------------------------------------------------

def test_learning_curve_band_is_percentiles_of_the_seeds(db):
    t = trials_of(db, data.TD3)
    fig = td3.learning_curves(t, data.TD3_ENV)
    rows = sql(db, "SELECT variant, extra FROM snn_trials t WHERE t.sweep_id = (SELECT id FROM snn_sweeps WHERE name = :n)",
               n=data.TD3)
    for variant in ("ann", "snn-uniform", "snn-random"):
        curves = np.array([[p[1] for p in json.loads(r.extra)["eval_curve"]] for r in rows if r.variant == variant])
        mean = next(tr for tr in fig.data if tr.name == variant)
        hi = next(tr for tr in fig.data if tr.name == f"{variant} p97")
        lo = next(tr for tr in fig.data if tr.name == f"{variant} p2")
        assert list(mean.y) == pytest.approx(list(curves.mean(axis=0)))
        assert list(lo.y) == pytest.approx(list(np.percentile(curves, 2, axis=0)))
        assert list(hi.y) == pytest.approx(list(np.percentile(curves, 97, axis=0)))
        assert lo.fill == "tonexty"
    assert fig.layout.xaxis.title.text == "environment steps"


def test_paired_ttest_hand_computed():
    df = pd.DataFrame({
        "env_id": ["E"] * 4, "status": ["completed"] * 4,
        "variant": ["snn-uniform", "snn-uniform", "snn-random", "snn-random"],
        "returns": [[1, 2, 3, 4], [3, 5, 4], [2, 4, 7, 8, 10], [4, 4, 4, 4]],
    })
    (res,) = stats.paired_training_ttest(df)
    # pairs over the shortest curve (3 episodes): uniform means [2, 3.5, 3.5], random means [3, 4, 5.5]
    # differences [-1, -0.5, -2]: mean -7/6, sample std sqrt(7/12), t = mean / (std / sqrt(3)) = -sqrt(7)
    assert res.n_pairs == 3
    assert res.mean_a == pytest.approx(3.0) and res.mean_b == pytest.approx(12.5 / 3)
    assert res.t == pytest.approx(-np.sqrt(7))
    assert res.p == pytest.approx(2 * sps.t.sf(np.sqrt(7), df=2))
    table = td3.ttest_table(df)
    assert table.rows[0][1].text == f"t = {-np.sqrt(7):.2f}, p = {res.p:.3f}"


def test_ttest_table_from_database(db):
    t = trials_of(db, data.TD3)
    rows = sql(db, "SELECT variant, seed, returns FROM snn_trials t JOIN snn_sweeps s ON s.id = t.sweep_id "
                   "WHERE s.name = :n", n=data.TD3)
    u = [json.loads(r.returns) for r in rows if r.variant == "snn-uniform"]
    r_ = [json.loads(r.returns) for r in rows if r.variant == "snn-random"]
    k = min(map(len, u + r_))
    want = sps.ttest_rel(np.mean([x[:k] for x in u], axis=0), np.mean([x[:k] for x in r_], axis=0))
    (res,) = stats.paired_training_ttest(t)
    assert (res.t, res.p, res.n_pairs) == (pytest.approx(want.statistic), pytest.approx(want.pvalue), k)
    assert res.t < 0  # the fixture's randomised variant earns more, the paper's sign


def test_firing_rate_table_equals_sql_average(db):
    t = trials_of(db, data.TD3)
    table = td3.firing_table(t)
    rows = sql(db, "SELECT variant, AVG(firing_rate_l1) AS l1, AVG(firing_rate_l2) AS l2, COUNT(*) AS n FROM "
                   "snn_trials t WHERE t.sweep_id = (SELECT id FROM snn_sweeps WHERE name = :n) AND network = 'snn' "
                   "GROUP BY variant", n=data.TD3)
    got = {r[1].text: r for r in table.rows}
    assert set(got) == {"snn-uniform", "snn-random"}  # the ANN has no spikes
    for r in rows:
        assert got[r.variant][2].text == str(r.n)
        assert got[r.variant][3].text == f"{100 * r.l1:.2f}%"
        assert got[r.variant][4].text == f"{100 * r.l2:.2f}%"


def decode_png(uri: str) -> np.ndarray:
    import base64
    import struct

    png = base64.b64decode(uri.split(",", 1)[1])
    w, h = struct.unpack(">II", png[16:24])
    pos, idat = 8, b""
    while pos < len(png):
        n = struct.unpack(">I", png[pos:pos + 4])[0]
        if png[pos + 4:pos + 8] == b"IDAT":
            idat += png[pos + 8:pos + 8 + n]
        pos += 12 + n
    raw = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(h, w + 1)
    return raw[:, 1:]


def test_raster_figure_shows_the_recorded_spikes(db):
    t = trials_of(db, data.TD3)
    d = site.SweepData(meta={"name": data.TD3, "kind": "td3"}, trials=t, raster_path=site._raster_locator(db, data.TD3))
    row = t[t["variant"] == "snn-random"].sort_values("metric").iloc[-1]
    path = d.raster_path(row)
    assert path is not None and path.name == f"{row['trial_id']}.raster.npz"
    layers, sim_time = td3.load_raster(path)
    assert sim_time == data.TD3_SIM_TIME
    assert [a.shape for a in layers] == [(data.TD3_RASTER_STEPS * data.TD3_SIM_TIME, w) for w in data.TD3_WIDTHS]
    fig = site._raster_for(d, data.TD3_ENV, "snn-random")
    for tr, layer, rate in zip(fig.data, layers, (row["firing_rate_l1"], row["firing_rate_l2"])):
        img = decode_png(tr.source)
        assert img.shape == layer.T.shape
        assert np.array_equal(img == 0, layer.T)  # a dark pixel per spike, neurons as rows
        assert layer.mean() == pytest.approx(rate)  # zero step 0 restored: same rate formula as the trainer's
    assert f"firing rate {100 * row['firing_rate_l1']:.2f}%" in fig.layout.annotations[0].text


# --- Optuna and the emulator --------------------------------------------------------------------

def test_optuna_figures_come_from_the_study(db):
    study = optuna_figs.load_study(db, data.OPTUNA)
    blocks = optuna_figs.study_figures(study)
    titles = [b.layout.title.text for b in blocks if hasattr(b, "layout")]
    for name in ("Optimisation history", "Parameter importance", "Parallel coordinates", "Slice plot"):
        assert any(t.startswith(name) for t in titles), (name, titles)
    history = blocks[0]
    values = [t.value for t in study.trials]
    assert list(history.data[0].y) == pytest.approx(values)
    stored = sql(db, "SELECT metric FROM snn_trials t WHERE t.sweep_id = (SELECT id FROM snn_sweeps WHERE name = :n) "
                     "ORDER BY t.id", n=data.OPTUNA)
    assert [r.metric for r in stored] == pytest.approx(values)  # the sweep's table and the study agree
    assert optuna_figs.load_study(db, "no-such-study") is None


@pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning")
def test_multi_objective_study_gets_a_pareto_front():
    import optuna

    study = optuna.create_study(directions=["maximize", "minimize"], sampler=optuna.samplers.RandomSampler(seed=1))
    study.optimize(lambda t: (t.suggest_float("alpha", 0, 1), t.suggest_float("threshold", 0, 1)), n_trials=8)
    study.set_metric_names(["return", "energy (J)"])  # as the optuna sweep names them
    blocks = optuna_figs.study_figures(study)
    titles = [b.layout.title.text for b in blocks if hasattr(b, "layout")]
    assert any(t.startswith("Optimisation history · energy (J)") for t in titles)
    pareto = next(b for b in blocks if hasattr(b, "layout") and b.layout.title.text.startswith("Pareto front"))
    front = {(round(t.values[0], 9), round(t.values[1], 9)) for t in study.best_trials}
    traces = [{(round(x, 9), round(y, 9)) for x, y in zip(tr.x, tr.y)} for tr in pareto.data]
    assert front in traces  # Optuna draws the best trials as a trace of their own


def test_emulator_figures_equal_the_stored_scores(db):
    t = trials_of(db, data.GRID)
    scored = emulator.scored_trials(t)
    rows = sql(db, "SELECT trial_id, scores, retention FROM snn_emulator_scores")
    assert len(scored) == len(rows) > 0
    fig = emulator.float_vs_emulated(scored)
    pts = dict(zip(fig.data[0].x, fig.data[0].y))
    for r in rows:
        s = json.loads(r.scores)
        assert pts[s["float_return_mean"]] == pytest.approx(s["emulated_return_mean"])
    responds = fig.data[0]
    assert responds.marker.cmin == 0 and responds.marker.cmax == 2  # retention's fixed scale, 1 in the middle
    assert all("training timing = " in h and "emulated with chip timing" in h for h in responds.text)
    pareto = emulator.energy_pareto(scored)
    front = pareto.data[1]
    assert "emulated return %{x" in front.hovertemplate and "<br>x: " not in front.hovertemplate
    # the front is non-dominated: along it, more reward costs more energy
    assert list(front.x) == sorted(front.x) and list(front.y) == sorted(front.y)
    heat = emulator.retention_heatmaps(scored)
    retention = [f for f in heat if "emulator retention" in f.layout.title.text]
    returns = [f for f in heat if "emulated return" in f.layout.title.text]
    assert sum(retention_cells(f) for f in retention) == sum(retention_cells(f) for f in returns) == len(rows)
    assert all(f.layout.coloraxis.cmin == 0 and f.layout.coloraxis.cmax == 2 for f in retention)


def test_results_emulator_summary_equals_sql(db):
    from snnsweep.results import emulator_summary

    summary = emulator_summary(trials_of(db, data.GRID))
    rows = sql(db, "SELECT t.timing, t.sim_time, t.encoding, count(*) AS n, avg(e.retention) AS r "
                   "FROM snn_emulator_scores e JOIN snn_trials t ON t.id = e.trial_id "
                   "JOIN snn_sweeps s ON s.id = t.sweep_id WHERE s.name = :name GROUP BY 1, 2, 3", name=data.GRID)
    got = {(r.timing, int(r.sim_time), r.encoding): (int(r.scored), r.retention_mean) for r in summary.itertuples()}
    assert len(got) == len(rows) > 0
    for r in rows:
        n, retention = got[(r.timing, r.sim_time, r.encoding)]
        assert n == r.n and retention == pytest.approx(r.r)


def retention_cells(fig) -> int:
    return int(sum(np.isfinite(np.asarray(tr.z, float)).sum() for tr in fig.data))


def test_pareto_mask_hand():
    reward = [10, 20, 20, 5, 30]
    energy = [1, 2, 3, 1, 10]
    assert stats.pareto_mask(reward, energy).tolist() == [True, True, False, False, True]


# --- the site -----------------------------------------------------------------------------------

def test_render_site(db, tmp_path):
    out = tmp_path / "dash"
    pages = {s: site.render_sweep(db, s, out) for s in (data.GRID, data.TD3, data.OPTUNA)}
    js = (out / "plotly.min.js").read_text(encoding="utf-8")
    assert js == plotly.offline.get_plotlyjs()
    assert sorted(p.name for p in out.rglob("plotly*.js")) == ["plotly.min.js"]  # written once
    for name, p in pages.items():
        assert p == out / name / "index.html"
        html = p.read_text(encoding="utf-8")
        assert '<script src="../plotly.min.js"></script>' in html
        assert "cdn.plot.ly" not in html and "https://" not in html.split("<body>")[0]
        n = sql(db, "SELECT COUNT(*) AS n FROM snn_trials t WHERE t.sweep_id = (SELECT id FROM snn_sweeps WHERE name = :n)",
                n=name)[0].n
        assert len(pd.read_csv(out / name / "trials.csv")) == n
    grid_html = pages[data.GRID].read_text(encoding="utf-8")
    for needle in ("Fig. 3", "Fig. 4", "Table 1", "Heatmaps", "Neuromorphic emulator", "Failed trials",
                   'http-equiv="refresh"'):  # the grid sweep is still running: the page reloads itself
        assert needle in grid_html
    assert 'http-equiv="refresh"' not in pages[data.TD3].read_text(encoding="utf-8")
    index = (out / "index.html").read_text(encoding="utf-8")
    for name in pages:
        assert f'href="{name}/index.html"' in index
    # a second render replaces files in place and leaves no temporary files behind
    site.render_sweep(db, data.TD3, out)
    assert not [p for p in out.rglob("*.tmp")]


def test_write_atomic_keeps_the_old_page_when_interrupted(tmp_path, monkeypatch):
    target = tmp_path / "index.html"
    files.write_atomic(target, "old page")

    def interrupted(src, dst):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        files.write_atomic(target, "new page")
    assert target.read_text() == "old page"
    assert [p.name for p in tmp_path.iterdir()] == ["index.html"]


@pytest.mark.parametrize("name", ["../evil", "a/b", "..", ".", ".hidden", "-x", "", "x" * 65, "a\\b", "a b"])
def test_sweep_names_cannot_escape_the_output_folder(name, tmp_path, db):
    with pytest.raises(UserError):
        site.render_sweep(db, name, tmp_path)
    assert not any(tmp_path.iterdir())


def test_unknown_sweep_is_a_user_error(db, tmp_path):
    with pytest.raises(UserError, match="no sweep named 'nope'"):
        site.render_sweep(db, "nope", tmp_path)


def test_page_without_results_says_so():
    df = hand_frame().assign(status="pending", metric=None, solved=None).reindex(columns=results.TRIAL_COLUMNS)
    df["trial_id"], df["env_id"], df["network"], df["variant"] = range(len(df)), "CartPole-v0", "snn", "snn-uniform"
    html = site.build_sweep_page(site.SweepData(meta={"name": "empty", "kind": "grid", "status": "running"}, trials=df))
    assert "No finished trials" in html and "Plotly.newPlot" not in html


def test_cli_report_and_bad_name(db, tmp_path):
    from typer.testing import CliRunner

    from snnsweep.cli import app

    ok = CliRunner().invoke(app, ["report", data.TD3, "--db", db, "--out", str(tmp_path)])
    assert ok.exit_code == 0, ok.output
    assert (tmp_path / data.TD3 / "index.html").exists() and str(tmp_path / data.TD3) in ok.output
    # through the console entry point: one line on stderr, exit 2, nothing written
    bad = run_cli("report", "../x", "--db", db, "--out", str(tmp_path / "bad"))
    assert bad.returncode == 2
    assert len(bad.stderr.strip().splitlines()) == 1 and "invalid sweep name" in bad.stderr
    assert not (tmp_path / "bad").exists()


def test_serve_on_loopback(db, tmp_path):
    site.render_sweep(db, data.TD3, tmp_path)
    server = make_server(tmp_path, "127.0.0.1", 0)
    host, port = server.server_address[:2]
    assert host == "127.0.0.1"
    th = threading.Thread(target=server.serve_forever, daemon=True)
    th.start()
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/{data.TD3}/index.html", timeout=10) as r:
            assert r.status == 200 and b"Fig. 5" in r.read()
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/plotly.min.js", timeout=10) as r:
            assert r.read(20).startswith(b"/**")
    finally:
        server.shutdown()
        server.server_close()
    with pytest.raises(UserError, match="no dashboards"):
        make_server(tmp_path / "empty", "127.0.0.1", 0)


@pytest.mark.parametrize("name", ["t\n", "../x", "", ".hidden", "x" * 65])
def test_a_page_is_refused_for_a_name_that_is_no_sweep_name(tmp_path: Path, name: str) -> None:
    """The page's folder is named by the sweep: the spec's one rule decides (a trailing newline included)."""
    with pytest.raises(UserError, match="invalid sweep name"):
        site.check_sweep_name(name, tmp_path)
    assert site.check_sweep_name("optuna-pendulum-smoke", tmp_path) == "optuna-pendulum-smoke"
