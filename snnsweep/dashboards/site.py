"""The static dashboard site: one page per sweep plus an index, read from the results database.

`render_sweep(db_url, sweep, out_dir)` writes `<out_dir>/<sweep>/index.html` (and trials.csv)
and refreshes `<out_dir>/index.html`; `render_index(db_url, out_dir)` writes the index alone.
plotly.js is written once as `<out_dir>/plotly.min.js` and pages load it by a relative path, so
the folder opens offline and can be copied anywhere. Every file is written atomically (temp file
+ os.replace), so an interrupted render never leaves half a page. The database is opened
read-only; nothing here writes to it.
"""
from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import plotly
import plotly.graph_objects as go
import plotly.offline

from snnsweep import spec
from snnsweep.dashboards import common, emulator, grid, optuna_figs, queries, stats, table1, td3
from snnsweep.dashboards.page import PLOTLY_JS, Block, Cell, Note, Section, Table, render_page
from snnsweep.errors import UserError
from snnsweep.files import write_atomic

SWEEP_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9._-]{0,63}$")  # the spec's rule: 1-64 chars, no leading . or -
REFRESH_RUNNING_S = 120  # a running sweep's page (made by `snnsweep report`) reloads itself
SPLIT_CANDIDATES = ("env_id", "timing", "sigma", "algorithm", "network")
TOP_N = 20


def check_sweep_name(name: str, out_dir: Path | None = None) -> str:
    """A sweep name (snnsweep.spec's rule) is a folder name under the output folder: refuse anything that could escape it."""
    spec.check_sweep_name(name)
    if out_dir is not None:
        root = Path(out_dir).resolve()
        target = (root / name).resolve()
        if target.parent != root:
            raise UserError(f"sweep name {name!r} would leave the output folder {root}")
    return name


def ensure_plotly_js(out_dir: Path) -> Path:
    """Write the installed plotly package's plotly.js bundle once (again only if the version changed)."""
    path = Path(out_dir) / PLOTLY_JS
    js = plotly.offline.get_plotlyjs()
    head = js[:200]
    if path.exists():
        with open(path, encoding="utf-8", errors="replace") as f:
            if f.read(200) == head and path.stat().st_size == len(js.encode("utf-8")):
                return path
    write_atomic(path, js)
    return path


# --- what a page is made of ----------------------------------------------------------------------

@dataclass
class SweepData:
    """Everything a sweep page shows, already read from the database (builders stay pure)."""

    meta: dict[str, Any]
    trials: pd.DataFrame
    study: Any = None  # optuna.Study for optuna sweeps
    raster_path: Callable[[pd.Series], Path | None] = lambda row: None
    reward_threshold: float | None = None
    notes: list[str] = field(default_factory=list)
    settings: dict[int, dict[str, Any]] = field(default_factory=dict)  # trial id -> TD3 eval_every, steps


def split_columns(trials: pd.DataFrame, exclude: tuple[str, ...] = ()) -> list[str]:
    """Parameters besides the grid axes that take several values in this sweep (each gets its own view)."""
    return [c for c in SPLIT_CANDIDATES if c in trials and c not in exclude and trials[c].dropna().nunique() > 1]


def split_views(trials: pd.DataFrame, cols: list[str]):
    if not cols:
        yield "", trials
        return
    for key, g in trials.groupby(cols, sort=True, dropna=False):
        key = key if isinstance(key, tuple) else (key,)
        yield " · " + stats.series_label(dict(zip(cols, key)), cols), g


def _fmt_time(v) -> str:
    if v is None or (isinstance(v, float) and np.isnan(v)) or v is pd.NaT:
        return "–"
    try:
        return pd.Timestamp(v).strftime("%Y-%m-%d %H:%M:%S")
    except (ValueError, TypeError):
        return str(v)


def fmt_duration(seconds: float | None) -> str:
    if seconds is None:
        return "–"
    if seconds < 120:
        return f"{seconds:.1f} s"
    if seconds < 7200:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.2f} h"


def status_line(counts, total: int) -> str:
    """'5 of 7 finished: 3 completed, 2 pruned, 0 failed, …' (pruned only where there are any)."""
    c = {s: int(counts.get(s, 0)) for s in ("completed", "pruned", "failed", "running", "pending")}
    ended = c["completed"] + c["pruned"] + c["failed"]
    shown = [s for s in c if c[s] or s not in ("pruned",)]
    return f"{ended} of {total} finished: " + ", ".join(f"{c[s]} {s}" for s in shown)


def time_rows(trials: pd.DataFrame, running: bool) -> list[list[Cell]]:
    """Wall time, the cores' busy time and throughput, from the trials' timestamps and measured durations."""
    use = stats.time_use(trials)
    if use.wall_s is None:
        wall = "not recorded (no finished trial has start and finish times)"
    else:
        wall = fmt_duration(use.wall_s) + (" so far" if running else "") + ", first trial start to last finish"
        if use.active_s is not None and use.active_s < 0.99 * use.wall_s:
            wall += f"; {fmt_duration(use.active_s)} of it with trials training (the rest: the sweep was stopped)"
    if use.busy_s is None:
        busy = "not recorded (no population run has a measured duration)"
    else:
        busy = f"{fmt_duration(use.busy_s)} over {use.runs} population run(s), one core each"
        if use.active_s:
            busy += f" (on average {use.busy_s / use.active_s:.1f} cores busy)"
        if use.runs_without_duration:
            busy += f"; {use.runs_without_duration} run(s) without a recorded duration left out"
    if use.env_steps is None:
        steps = "not recorded"
    else:
        rates = []
        if use.steps_per_s is not None:
            rates.append(f"{use.steps_per_s:,.0f} per second of wall time")
        if use.steps_per_busy_s is not None:
            rates.append(f"{use.steps_per_busy_s:,.0f} per core-second")
        steps = f"{use.env_steps:,}" + (f" ({', '.join(rates)})" if rates else "")
    return [[Cell("wall time"), Cell(wall)], [Cell("busy time (cores)"), Cell(busy)],
            [Cell("environment steps"), Cell(steps)]]


def overview_section(data: SweepData) -> Section:
    t, m = data.trials, data.meta
    counts = t["status"].value_counts() if len(t) else pd.Series(dtype=int)
    total = int(m.get("n_trials") or len(t))
    rows = [[Cell(k), Cell(str(v))] for k, v in [
        ("sweep", m.get("name")), ("kind", m.get("kind")), ("algorithm", m.get("algorithm", "")),
        ("environment(s)", ", ".join(sorted(t["env_id"].dropna().unique())) if len(t) else "–"),
        ("status", m.get("status")), ("preset", m.get("preset") or "–"),
        ("created", _fmt_time(m.get("created_at"))), ("started", _fmt_time(m.get("started_at"))),
        ("finished", _fmt_time(m.get("finished_at"))),
    ]]
    rows.append([Cell("trials"), Cell(status_line(counts, total))])
    if len(t):
        rows += time_rows(t, m.get("status") == "running")
    blocks: list[Block] = [Table(["", ""], rows, caption="Sweep")]
    blocks += [Note(n, "warn") for n in data.notes]
    blocks.append(Note("The table of every trial, for your own analysis:", link=("trials.csv", "trials.csv")))
    return Section("Overview", blocks, anchor="overview")


def failures_section(trials: pd.DataFrame) -> Section | None:
    f = trials[trials["status"] == "failed"]
    if f.empty:
        return None
    cols = [c for c in ("trial_id", "env_id", "variant", "sim_time", "encoding", "alpha", "threshold", "seed") if c in f]
    rows = [[Cell(str(r[c])) for c in cols] + [Cell(str(r.get("error") or "")[:300])] for _, r in f.head(50).iterrows()]
    return Section("Failed trials", [Table(cols + ["error"], rows,
                                           caption=f"{len(f)} failed trial(s)" + (" (first 50)" if len(f) > 50 else ""))],
                   anchor="failed")


def emulator_section(data: SweepData) -> Section | None:
    scored = emulator.scored_trials(data.trials)
    if scored.empty:
        return None
    figs = emulator.emulator_blocks(scored)
    if not any(isinstance(b, go.Figure) for b in figs):
        return Section("Neuromorphic emulator", [Note("Emulator scores exist but none has a return yet.")],
                       anchor="emulator")
    return Section("Neuromorphic emulator", figs, anchor="emulator",
                   intro="Closed-loop scores of the trained spiking networks on the fixed-point (Loihi-style) emulator. "
                         "Energies are estimates from published per-operation figures, not measurements.")


def spikes_pareto(trials: pd.DataFrame, title: str) -> Block | None:
    """Reward against mean firing rate (the paper's suggested second metric: fewer spikes, same reward)."""
    d = trials[trials["status"] == "completed"].copy()
    if d.empty:
        return None
    d["firing"] = d[["firing_rate_l1", "firing_rate_l2"]].mean(axis=1)
    return common.pareto_figure(d, "metric", "firing", x_title="reward (the sweep's metric)",
                                y_title="mean firing rate, hidden layers (%)", y_scale=100.0, title=title,
                                x_name="reward", y_name="mean firing rate (%)")


def _no_metric_note(trials: pd.DataFrame) -> Note:
    """Why a metric figure is empty: nothing finished yet, or runs too short for a 100-episode window."""
    if trials["status"].isin(stats.FINISHED).any():
        return Note("No finished trial has a metric: the metric is the best 100-episode average, so a trial "
                    "needs at least 100 episodes (a smoke preset has fewer).")
    return Note("No finished trials yet.")


def fig3_intro(trials: pd.DataFrame, reward_threshold: float | None) -> str:
    """What Fig. 3 shows and how to read it; the slider is named only where the figure has one."""
    several = trials["sim_time"].dropna().nunique() > 1
    solved = f" The translucent plane is the solved level (reward {reward_threshold:g})." if (
        reward_threshold is not None) else ""
    return ("Metric: the maximum 100-episode average of the training return. Drag to rotate"
            + ("; the slider selects the simulation time. " if several else ". ")
            + "Cells average over seeds when a configuration has several. A plane with failed or pending cells "
              f"is drawn through its measured cells, and the empty cells are marked on the floor by why they are "
              f"empty.{solved}")


def grid_sections(data: SweepData) -> list[Section]:
    t = data.trials
    splits = split_columns(t)
    no_metric = _no_metric_note(t)
    surf: list[Block] = []
    heat: list[Block] = []
    for suffix, g in split_views(t, splits):
        surf.append(grid.reward_surfaces(g, suffix, data.reward_threshold) or no_metric)
        for value in ("metric", "episodes_to_solve", "firing_rate"):
            fig = grid.metric_heatmaps(g, value, suffix)
            if fig is not None:
                heat.append(fig)
    if all(b is no_metric for b in surf):
        surf = [no_metric]  # one note, not one per timing
    series = ["encoding"] + splits
    fig4 = grid.mean_reward_vs_sim_time(t, series) or no_metric
    table = table1.table1_vs_paper(t, all_times=False) or Note("No finished trials yet.")
    out = [
        Section("Reward surfaces (Fig. 3)", surf, anchor="fig3", intro=fig3_intro(t, data.reward_threshold)),
        Section("Robustness vs simulation time (Fig. 4, Table 1)", [fig4, table], anchor="fig4"),
        Section("Heatmaps", heat or [no_metric], anchor="heatmaps",
                intro="The same grid flat: reward, learning speed (episodes until the 100-episode average first "
                      "reached the threshold) and firing rate. Cells without a result are marked: × failed, "
                      "○ not run yet, ◇ finished without a metric."),
        # both rank by the metric: when trials finished without one, say why (not "no trials yet")
        Section("Best configurations", [grid.top_table(t, TOP_N) or no_metric,
                                        spikes_pareto(t, "Reward vs spiking activity: Pareto front")
                                        or no_metric], anchor="top"),
    ]
    return out


def no_eval_curve_note(data: SweepData, env: str) -> Note:
    """Why an environment has no evaluation curve: the spec switched evaluations off, none is due yet, or
    the budget ended before the first."""
    t = data.trials[data.trials["env_id"] == env]
    every = {data.settings.get(int(i), {}).get("eval_every") for i in t["trial_id"]} - {None}
    if every and not any(every):
        return Note(f"{env}: no evaluation curve, because this sweep's trials train with eval_every = 0 (no "
                    "evaluations during training). The training return per episode is plotted instead, and the "
                    "final evaluation is in the table below.")
    period = f" (an evaluation every {', '.join(f'{e:,}' for e in sorted(every))} environment steps)" if every else ""
    if t["status"].isin(("pending", "running")).any():
        return Note(f"{env}: no evaluation point recorded yet{period}.")
    return Note(f"{env}: no evaluation curve recorded{period}; the trials ended before their first evaluation.")


def td3_sections(data: SweepData) -> list[Section]:
    t = data.trials
    envs = sorted(t["env_id"].dropna().unique())
    curves: list[Block] = []
    for env in envs:
        curves.append(td3.learning_curves(t, env) or no_eval_curve_note(data, env))
        fig = td3.training_curves(t, env)
        if fig is not None:
            curves.append(fig)
    rasters: list[Block] = []
    for env in envs:
        for variant in ("snn-uniform", "snn-random"):
            fig = _raster_for(data, env, variant)
            if fig is not None:
                rasters.append(fig)
    return [
        Section("Learning curves (Fig. 5)", curves, anchor="fig5"),
        Section("Uniform vs randomised membranes (Table 3)",
                [td3.ttest_table(t) or Note("This sweep has no snn-uniform or snn-random trials: Table 3 compares "
                                            "the two.")],
                anchor="table3"),
        Section("Firing rates (Table 4)", [td3.firing_table(t) or Note("No completed spiking trials yet.")],
                anchor="table4"),
        Section("Spike raster (Fig. 6)", rasters or [Note("No spike raster recorded yet.")], anchor="fig6",
                intro="The first evaluation episode of the best seed per variant."),
        Section("Final evaluation", [grid.top_table(t, TOP_N, caption="Trials by final evaluation return")
                                     or Note("No completed trials yet.")], anchor="top"),
    ]


def _raster_for(data: SweepData, env: str, variant: str):
    return td3.best_raster_figure(data.trials, env, variant, data.raster_path)


def optuna_sections(data: SweepData) -> list[Section]:
    t = data.trials
    if data.study is None:
        figs: list[Block] = [Note("The Optuna study is not in the database yet.")]
    else:
        figs = optuna_figs.study_figures(data.study)
    return [
        Section("Optuna study", figs, anchor="optuna",
                intro="Optuna's own visualisations of the study stored in the same database."),
        Section("Best configurations", [grid.top_table(t, TOP_N) or Note("No completed trials yet."),
                                        spikes_pareto(t, "Reward vs spiking activity: Pareto front")
                                        or Note("No firing rates recorded yet.")], anchor="top"),
    ]


KIND_SECTIONS = {"grid": grid_sections, "td3": td3_sections, "optuna": optuna_sections}


def sweep_sections(data: SweepData) -> list[Section]:
    """The sections of one sweep page (pure: everything comes from `data`)."""
    kind = data.meta.get("kind", "grid")
    sections = [overview_section(data)]
    if data.trials.empty:
        sections.append(Section("Results", [Note("This sweep has no trials.")]))
    else:
        sections += KIND_SECTIONS.get(kind, grid_sections)(data)
    for extra in (emulator_section(data), failures_section(data.trials)):
        if extra is not None:
            sections.append(extra)
    return sections


def figures_of(sections: list[Section]) -> list[go.Figure]:
    return [b for s in sections for b in s.blocks if isinstance(b, go.Figure)]


def build_sweep_page(data: SweepData, sections: list[Section] | None = None) -> str:
    """The HTML of one sweep page."""
    kind = data.meta.get("kind", "grid")
    running = data.meta.get("status") == "running"
    return render_page(
        f"{data.meta.get('name')} · {kind} sweep", sections or sweep_sections(data), plotly_src=f"../{PLOTLY_JS}",
        subtitle=f"status: {data.meta.get('status')}", links=[("← all sweeps", "../index.html")],
        refresh_s=REFRESH_RUNNING_S if running else None,
    )


def build_index_page(sweeps: pd.DataFrame, counts: dict[str, dict[str, int]], rendered: set[str],
                     studies: list[str] = ()) -> str:
    """The index: every sweep with status, progress and a link to its page; the rendered studies."""
    rows = []
    for _, s in sweeps.iterrows():
        name = str(s["name"])
        c = counts.get(name, {})
        total = int(s.get("n_trials") or sum(c.values()))
        done = int(c.get("completed", 0) + c.get("failed", 0) + c.get("pruned", 0))
        link = f"{name}/index.html" if name in rendered else None
        rows.append([
            Cell(name, href=link, title=None if link else "not rendered yet: snnsweep report " + name),
            Cell(str(s.get("kind", ""))), Cell(str(s.get("algorithm", ""))), Cell(str(s.get("status", ""))),
            Cell(f"{done} / {total}", numeric=True, title=status_line(c, total)),
            Cell(str(c.get("pruned", 0)), numeric=True), Cell(str(c.get("failed", 0)), numeric=True),
            Cell(_fmt_time(s.get("created_at"))), Cell(_fmt_time(s.get("finished_at"))),
        ])
    blocks: list[Block] = [Table(["sweep", "kind", "algorithm", "status", "finished trials", "pruned", "failed",
                                  "created", "finished"], rows, caption=f"{len(rows)} sweep(s)",
                                 note="Finished: completed, pruned (Optuna stopped them early) and failed trials."
                                 )] if rows else [
        Note("The results database has no sweeps yet. Run one, e.g. `snnsweep grid cartpole --preset quick`.")]
    sections = [Section("Sweeps", blocks, anchor="sweeps")]
    if studies:
        # the explanation as the section's intro: a caption is as narrow as its one-column table
        sections.append(Section("Studies", [Table(["study"], [[Cell(n, href=f"{STUDIES}/{n}/index.html")]
                                                              for n in studies])],
                                anchor="studies", intro="Several sweeps read together against the paper."))
    return render_page("snnsweep dashboards", sections, plotly_src=None,
                       subtitle="static pages rendered from the results database")


# --- reading the database and writing files ------------------------------------------------------

def _reward_threshold(env_ids) -> float | None:
    """The environment's reward threshold from gymnasium's registry (CartPole-v0: 195), for captions only."""
    try:
        import gymnasium as gym

        values = {gym.spec(e).reward_threshold for e in env_ids}
    except Exception:  # an env unknown to gymnasium (or gymnasium missing): the caption goes without
        return None
    return values.pop() if len(values) == 1 else None


def _raster_locator(db_url: str, sweep: str) -> Callable[[pd.Series], Path | None]:
    """Each trial's spike raster, as recorded with it: beside its checkpoint (<dir>/<id>.raster.npz), or
    where `snnsweep import` wrote the one its export carried."""
    from snnsweep import results
    from snnsweep.results.artifacts import recorded, stored_file

    engine = results.connect_readonly(db_url)
    try:
        paths = {trial_id: path for trial_id, _, path, _ in recorded(engine, sweep, "raster.npz")}
    finally:
        engine.dispose()

    def locate(row: pd.Series) -> Path | None:
        path = paths.get(int(row["trial_id"]))
        return stored_file(path, db_url) if path else None

    return locate


TD3_SETTINGS = ("eval_every", "steps")


def _load_sweep_data(db_url: str, sweep: str) -> SweepData:
    from snnsweep import results
    from snnsweep.results.engine import resolve_url

    url = resolve_url(db_url)
    engine = results.connect_readonly(url)
    try:
        sweeps = results.load_sweeps(engine)
        trials = results.load_trials(engine, sweep)  # raises UserError naming the known sweeps
        meta_row = sweeps[sweeps["sweep"] == sweep]
        meta = meta_row.iloc[0].to_dict() if len(meta_row) else {}
        settings = queries.trial_settings(engine, sweep, TD3_SETTINGS) if meta.get("algorithm") == "td3" else {}
    finally:
        engine.dispose()
    meta["name"] = sweep
    meta["n_trials"] = meta.get("trials", len(trials))
    data = SweepData(meta=meta, trials=trials, raster_path=_raster_locator(url, sweep),
                     reward_threshold=_reward_threshold(trials["env_id"].dropna().unique()), settings=settings)
    if meta.get("kind") == "optuna":
        data.study = optuna_figs.load_study(url, sweep)
        if data.study is None:
            data.notes.append(f"No Optuna study named {sweep!r} in this database.")
    return data


def write_trials_csv(trials: pd.DataFrame, folder: Path) -> None:
    cols = [c for c in trials.columns if c not in ("returns", "extra", "emulator", "firing_rates")]
    write_atomic(folder / "trials.csv", trials[cols].to_csv(index=False))


def render_sweep(db_url: str | None, sweep: str, out_dir: str | Path = "dashboards", *, images: bool = False,
                 browser: str | None = None, index: bool = True) -> Path:
    """Render one sweep's page (and refresh the index); returns the path of the sweep's index.html.

    images: also every figure as PNG and SVG in `<out>/<sweep>/images/` (needs Chromium: found, or
    `browser`; checked before anything is written).
    """
    out = Path(out_dir)
    check_sweep_name(sweep, out)
    if images:
        from snnsweep.dashboards.images import find_browser

        browser = find_browser(browser)
    data = _load_sweep_data(db_url, sweep)
    sections = sweep_sections(data)
    page = build_sweep_page(data, sections)
    folder = out / sweep
    if images:  # drawn first: a browser that fails leaves the previous page and images as they were
        from snnsweep.dashboards.images import write_page_images

        write_page_images(figures_of(sections), folder / "images", browser=browser)
    ensure_plotly_js(out)
    write_trials_csv(data.trials, folder)
    target = folder / "index.html"
    write_atomic(target, page)
    if index:
        render_index(db_url, out)
    return target


STUDIES = "studies"  # <out>/studies/<name>/index.html


def render_index(db_url: str | None, out_dir: str | Path = "dashboards") -> Path:
    """Write `<out_dir>/index.html` listing every sweep in the database with status and a link."""
    from snnsweep import results
    from snnsweep.results.engine import resolve_url

    out = Path(out_dir)
    engine = results.connect_readonly(resolve_url(db_url))
    try:
        sweeps = results.load_sweeps(engine)
        counts = queries.status_counts(engine)
    finally:
        engine.dispose()
    sweeps = sweeps.rename(columns={"sweep": "name", "trials": "n_trials"})
    rendered = {n for n in counts if SWEEP_NAME.match(n) and (out / n / "index.html").exists()}
    studies = sorted(p.parent.name for p in (out / STUDIES).glob("*/index.html"))
    target = out / "index.html"
    write_atomic(target, build_index_page(sweeps, counts, rendered, studies))
    return target
