"""Pages that never say what they did not measure, and figures that survive real data: n/a instead of
0%, the reason a TD3 figure or test is missing, pruned trials counted, wall/busy time instead of a
per-trial sum, failed and pending grid cells marked, Fig. 3 with holes, Optuna's widths and numbering,
the tables' and axes' labels."""
from __future__ import annotations

import json
from datetime import datetime, timedelta

import numpy as np
import pandas as pd
import pytest

import support.dashboards_data as data
from snnsweep import results
from snnsweep.dashboards import emulator, grid, optuna_figs, page, site, stats, table1, td3
from support.dashboards_data import sql


def page_of(url: str, sweep: str) -> str:
    d = site._load_sweep_data(url, sweep)
    return site.build_sweep_page(d)


def frame(rows: list[dict]) -> pd.DataFrame:
    """A load_trials-shaped frame from a few hand-written rows."""
    df = pd.DataFrame(rows).reindex(columns=results.TRIAL_COLUMNS)
    for col, default in (("network", "snn"), ("variant", "snn-uniform"), ("env_id", "CartPole-v0"),
                         ("timing", "reference")):
        df[col] = df[col].astype(object).fillna(default)
    df["beta"] = df["alpha"]
    df["trial_id"] = range(1, len(df) + 1)
    df["extra"] = [e if isinstance(e, dict) else {} for e in df["extra"]]
    return df


# --- 2. honest empty states ------------------------------------------------------------------------

def test_table1_is_na_with_the_reason_when_no_trial_has_a_metric():
    rows = [dict(sim_time=3, encoding=e, alpha=a, threshold=0.5, status="completed", metric=None, solved=False,
                 returns=[20.0] * 12) for e in ("one-neuron", "two-neuron") for a in (0.5, 1.0)]
    table = table1.table1_vs_paper(frame(rows), all_times=False)
    assert [table.rows[0][i].text for i in (1, 4)] == ["n/a", "n/a"]  # was 0.00%: "nothing solved"
    assert "2 completed trial(s) without a metric" in table.rows[0][1].title
    assert "longest run recorded 12 episodes" in table.note
    # one measured trial in the cell: its percentage over the measured ones only
    rows[0].update(metric=199.0, solved=True, returns=[199.0] * 120)
    c = stats.crossing_counts(frame(rows), ["encoding"]).set_index("series")
    assert c.loc["one-neuron", ["solved", "total", "unmeasured"]].tolist() == [1, 1, 1]
    assert c.loc["one-neuron", "percent"] == 100.0 and np.isnan(c.loc["two-neuron", "percent"])


def test_td3_page_says_why_there_is_no_evaluation_curve_and_why_no_ttest(db):
    html = page_of(db, data.SHORT_TD3)
    assert "eval_every = 0" in html
    assert "no evaluation curve recorded yet" not in html
    # Table 3: both variants completed, the real reason is one pair
    assert "Needs completed snn-uniform and snn-random trials" not in html
    (res,) = stats.paired_training_ttest(results.load_trials(db, data.SHORT_TD3))
    assert res.n_pairs == 1 and np.isnan(res.t) and res.reason.startswith("1 pair")
    table = td3.ttest_table(results.load_trials(db, data.SHORT_TD3))
    assert table.rows[0][1].text == "n/a" and "1 pair" in table.rows[0][-1].text


def test_one_episode_training_curve_is_drawn_with_markers(db):
    t = results.load_trials(db, data.SHORT_TD3)
    fig = td3.training_curves(t, data.SHORT_TD3_ENV)
    means = [tr for tr in fig.data if tr.name in ("ann", "snn-uniform", "snn-random")]
    assert len(means) == 3
    for tr in means:
        assert len(tr.x) == 1 and "markers" in tr.mode  # a one-point line alone draws nothing
    rets = {r.variant: [] for r in sql(db, "SELECT variant FROM snn_trials")}
    for r in sql(db, "SELECT variant, returns FROM snn_trials t JOIN snn_sweeps s ON s.id = t.sweep_id "
                     "WHERE s.name = :n", n=data.SHORT_TD3):
        rets[r.variant].append(float(r.returns.strip("[]")))
    for tr in means:
        assert tr.y[0] == pytest.approx(np.mean(rets[tr.name]))


def test_pruned_trials_are_counted_as_finished_on_the_page_and_the_index(db, tmp_path):
    html = page_of(db, data.PRUNED)
    assert "5 of 5 finished: 3 completed, 2 pruned, 0 failed" in html  # was "3 of 5 finished"
    site.render_sweep(db, data.PRUNED, tmp_path)
    index = (tmp_path / "index.html").read_text(encoding="utf-8")
    row = index[index.index(f">{data.PRUNED}<"):].split("</tr>")[0]
    assert ">5 / 5<" in row and '<td class="num">2</td>' in row  # finished, then the pruned column


def test_parameter_importance_says_how_few_trials_it_was_fitted_to():
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(direction="maximize", sampler=optuna.samplers.RandomSampler(seed=3))
    study.optimize(lambda t: t.suggest_float("alpha", 0, 1) - t.suggest_float("threshold", 0, 1), n_trials=3)
    blocks = optuna_figs.study_figures(study)
    notes = [b.text for b in blocks if isinstance(b, page.Note)]
    assert any("only 3 completed trials" in n for n in notes), notes


def test_time_use_counts_a_population_once_and_leaves_out_pauses():
    t0 = datetime(2025, 1, 1, 12, 0, 0)
    at = [t0 + timedelta(seconds=s) for s in (0, 100, 20, 70, 1000, 1010)]
    rows = [  # population A: 2 members, 100 s; B: 2 members, 50 s, overlapping A; C after a 930 s pause
        dict(population="A", started_at=at[0], finished_at=at[1], wall_time_s=100.0, env_steps=2000),
        dict(population="A", started_at=at[0], finished_at=at[1], wall_time_s=100.0, env_steps=2000),
        dict(population="B", started_at=at[2], finished_at=at[3], wall_time_s=50.0, env_steps=1000),
        dict(population="B", started_at=at[2], finished_at=at[3], wall_time_s=50.0, env_steps=1000),
        dict(population="C", started_at=at[4], finished_at=at[5], wall_time_s=10.0, env_steps=100),
        dict(population="D", started_at=None, finished_at=None, wall_time_s=None, env_steps=None, status="pending"),
    ]
    df = frame([{"status": "completed", **r} for r in rows])
    use = stats.time_use(df)
    assert use.wall_s == 1010 and use.active_s == 110  # the pause is not training time
    assert use.busy_s == 160 and use.runs == 3  # per-trial sum would be 310
    assert use.env_steps == 6100 and use.steps_per_s == pytest.approx(6100 / 1010)
    assert use.steps_per_busy_s == pytest.approx(6100 / 160)
    cells = {r[0].text: r[1].text for r in site.time_rows(df, running=False)}
    assert cells["wall time"].startswith("16.8 min") and "110.0 s of it with trials training" in cells["wall time"]
    assert cells["busy time (cores)"].startswith("2.7 min over 3 population run(s)")
    assert "6 per second of wall time" in cells["environment steps"]


def test_time_use_of_an_optuna_trial_without_a_duration_uses_its_timestamps():
    t0 = datetime(2025, 1, 1)
    rows = [dict(status="pruned", population="p", started_at=t0 + timedelta(seconds=s), finished_at=t0 +
                 timedelta(seconds=40), wall_time_s=None, env_steps=500, extra={"optuna_trial": 4}) for s in (0, 1)]
    use = stats.time_use(frame(rows))
    assert use.runs == 1 and use.busy_s == 40.0  # both seeds are one Optuna trial, timed by its first start


def test_grid_overview_reports_wall_busy_time_and_throughput_not_a_per_trial_sum(db):
    html = page_of(db, data.GRID)
    assert "sum over trials" not in html
    assert "busy time (cores)" in html and "per second of wall time" in html
    runs = sql(db, "SELECT population, t.started_at, MAX(wall_time_s) AS w FROM snn_trials t JOIN snn_sweeps s "
                   "ON s.id = t.sweep_id WHERE s.name = :n AND t.status IN ('completed', 'failed') "
                   "GROUP BY population, t.started_at", n=data.GRID)
    use = stats.time_use(results.load_trials(db, data.GRID))
    assert use.runs == len(runs) and use.busy_s == pytest.approx(sum(r.w for r in runs))
    total = sql(db, "SELECT SUM(wall_time_s) AS w FROM snn_trials t JOIN snn_sweeps s ON s.id = t.sweep_id "
                    "WHERE s.name = :n", n=data.GRID)[0].w
    assert use.busy_s < total / 5  # a population's time is counted once, not once per member


def _cells(tr) -> set[tuple[float, float]]:
    return {(float(x), float(y)) for x, y in zip(tr.x, tr.y)}


def test_heatmaps_mark_failed_and_not_yet_run_cells_distinctly(db):
    t = results.load_trials(db, data.GRID)
    ref = t[t["timing"] == "reference"]
    fig = grid.metric_heatmaps(ref, "metric")
    by_state = {}
    for tr in fig.data:
        if tr.type == "scatter":
            by_state.setdefault(tr.legendgroup, set()).update(
                (tr.xaxis, x, y) for x, y in zip(tr.x, tr.y))
    rows = sql(db, "SELECT sim_time, encoding, alpha, threshold, t.status FROM snn_trials t JOIN snn_sweeps s "
                   "ON s.id = t.sweep_id WHERE s.name = :n AND timing = 'reference'", n=data.GRID)
    failed = {(r.sim_time, r.encoding, r.alpha, r.threshold) for r in rows if r.status == "failed"}
    open_ = {(r.sim_time, r.encoding, r.alpha, r.threshold) for r in rows if r.status in ("pending", "running")}
    assert failed and open_  # the fixture has both
    n_marked = {k: len(v) for k, v in by_state.items()}
    assert n_marked == {stats.CELL_FAILED: len(failed), stats.CELL_OPEN: len(open_)}
    names = {tr.legendgroup: tr.name for tr in fig.data if tr.type == "scatter" and tr.showlegend}
    assert names == {stats.CELL_FAILED: "failed", stats.CELL_OPEN: "not run yet (pending or running)"}
    # each marker sits on its cell: the subplot of its T and encoding, its decay and threshold
    for tr in fig.data:
        if tr.type != "scatter":
            continue
        heat = next(h for h in fig.data if h.type == "heatmap" and h.xaxis == tr.xaxis)
        T, enc = heat.name.removeprefix("T=").split(" · ")
        want = failed if tr.legendgroup == stats.CELL_FAILED else open_
        assert {(int(T), enc, x, y) for x, y in _cells(tr)} <= want


def test_a_single_threshold_gets_a_single_tick():
    rows = [dict(sim_time=3, encoding="one-neuron", alpha=a, threshold=0.5, status="completed", metric=m,
                 solved=False, firing_rate_l1=0.1, firing_rate_l2=0.2) for a, m in ((0.5, 20.0), (1.0, 30.0))]
    fig = grid.metric_heatmaps(frame(rows), "firing_rate")
    assert list(fig.layout.yaxis.tickvals) == [0.5]  # not an axis from 0 to 1
    assert list(fig.layout.xaxis.tickvals) == [0.5, 1.0]


# --- 3. figures that survive real data ----------------------------------------------------------

def hole_plane() -> pd.DataFrame:
    """A 3 x 3 plane whose centre failed and one corner is still pending."""
    rows = []
    for a in (0.0, 0.5, 1.0):
        for th in (0.2, 0.6, 1.0):
            status, metric = "completed", 100 + 50 * a - 40 * th
            if (a, th) == (0.5, 0.6):
                status, metric = "failed", None
            if (a, th) == (1.0, 1.0):
                status, metric = "pending", None
            rows.append(dict(sim_time=3, encoding="one-neuron", alpha=a, threshold=th, status=status, metric=metric,
                             solved=bool(metric and metric >= 195)))
    return frame(rows)


def test_fig3_plane_with_holes_is_a_surface_through_the_measured_cells():
    fig = grid.reward_surfaces(hole_plane(), solved_level=195.0)
    (mesh,) = [tr for tr in fig.data if tr.type == "mesh3d"]  # before: a Surface with NaN, drawn as nothing
    assert len(mesh.x) == 7 and mesh.delaunayaxis == "z"
    for x, y, z in zip(mesh.x, mesh.y, mesh.z):
        assert z == pytest.approx(100 + 50 * x - 40 * y)
    marks = {tr.name: list(zip(tr.x, tr.y)) for tr in fig.data if tr.type == "scatter3d" and tr.legendgroup}
    assert marks == {"failed": [(0.5, 0.6)], "not run yet (pending or running)": [(1.0, 1.0)]}
    (plane,) = [tr for tr in fig.data if tr.name == "solved level (reward 195)"]
    assert np.asarray(plane.z).tolist() == [[195.0, 195.0], [195.0, 195.0]]
    assert fig.layout.scene.zaxis.range[1] >= 195  # the plane is inside the scene


def test_optuna_figures_take_the_page_width(db):
    study = optuna_figs.load_study(db, data.OPTUNA)
    figs = [b for b in optuna_figs.study_figures(study) if hasattr(b, "layout")]
    slice_plot = next(f for f in figs if f.layout.title.text.startswith("Slice plot"))
    assert slice_plot.layout.width is None and slice_plot.layout.autosize  # Optuna set 300 px per parameter
    assert all(f.layout.width is None for f in figs)
    history = next(f for f in figs if f.layout.title.text.startswith("Optimisation history"))
    assert "Optuna trial" in history.layout.xaxis.title.text


def test_optuna_top_table_shows_optuna_numbers_beside_our_ids(db):
    t = results.load_trials(db, data.OPTUNA)
    table = grid.top_table(t, 5)
    assert table.columns[:2] == ["trial id", "Optuna trial"]
    study = optuna_figs.load_study(db, data.OPTUNA)
    value_of = {tr.number: tr.value for tr in study.trials}
    reward = table.columns.index("reward")
    for row in table.rows:  # the Optuna number names the study trial with the row's value
        assert value_of[int(row[1].text)] == pytest.approx(float(row[reward].text), abs=0.006)
    stored = {r.id: json.loads(r.extra)["optuna_trial"] for r in sql(
        db, "SELECT t.id, extra FROM snn_trials t JOIN snn_sweeps s ON s.id = t.sweep_id WHERE s.name = :n",
        n=data.OPTUNA)}
    assert all(int(r[1].text) == stored[int(r[0].text)] for r in table.rows)
    assert any(int(r[0].text) != int(r[1].text) for r in table.rows)  # two numberings, both shown


def test_final_evaluation_table_has_a_variant_column(db):
    table = grid.top_table(results.load_trials(db, data.TD3), 20)
    col = table.columns.index("variant")
    assert {r[col].text for r in table.rows} == {"ann", "snn-uniform", "snn-random"}


def test_energy_axis_and_retention_titles_say_what_they_show(db):
    scored = emulator.scored_trials(results.load_trials(db, data.GRID))
    fig = emulator.energy_figure(scored)
    assert fig.layout.xaxis.title.text == "encoding"  # was "group"
    returns, retention = emulator.retention_heatmaps(scored)  # the emulated return beside the retention
    assert "emulated return" in returns.layout.title.text and "emulator retention" in retention.layout.title.text
    for heat in (returns, retention):
        assert "trained with chip timing" in heat.layout.title.text and "T = 5" in heat.layout.title.text
        assert "emulated with chip timing" in heat.layout.title.text
    assert fig.layout.yaxis.type == "log" and all(t.endswith(" nJ") for t in fig.layout.yaxis.ticktext)


def test_trials_csv_is_a_link(db):
    html = page_of(db, data.TD3)
    assert '<a href="trials.csv">trials.csv</a>' in html
