"""A study: several sweeps read together against the paper (Table 1, Fig. 4, Fig. 5 per environment,
Tables 3 and 4 with a row per environment, the emulator per sweep), each number beside the paper's.

`render_study(db_url, name, sweeps, out_dir)` writes `<out>/studies/<name>/index.html` (and renders
the member sweeps' own pages). The builders below are pure functions of a trials frame (the
members' `load_trials` frames concatenated; the `sweep` column says whose), so other documents
(docs/REPRODUCTION.md) can draw the same figures and tables; the published values come from
paper_values.py.
"""
from __future__ import annotations

import fnmatch
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from snnsweep.dashboards import emulator, grid, paper_values, queries, stats, table1, td3
from snnsweep.dashboards.page import PLOTLY_JS, Block, Cell, Note, Section, Table, render_page
from snnsweep.dashboards.site import (
    STUDIES,
    SWEEP_NAME,
    check_sweep_name,
    ensure_plotly_js,
    fig3_intro,
    figures_of,
    fmt_duration,
    render_index,
    render_sweep,
    split_columns,
    split_views,
    status_line,
)
from snnsweep.dashboards.table1 import table1_vs_paper, table1_vs_paper_figure  # noqa: F401  (documented here)
from snnsweep.errors import UserError
from snnsweep.files import write_atomic

NOT_PUBLISHED = "not published"
PAPER_HEAD = "paper"


def _pct(v) -> str:
    return "–" if v is None or pd.isna(v) else f"{v:.2f}%"


def _diff(ours, paper, unit: str = "") -> str:
    if ours is None or paper is None or pd.isna(ours) or pd.isna(paper):
        return "–"
    return f"{ours - paper:+.2f}{unit}"


# --- Section 3: the grid ------------------------------------------------------------------------

def grid_sections(trials: pd.DataFrame) -> list[Section]:
    g = trials[trials["kind"] == "grid"]
    if g.empty:
        return [Section("Membrane-parameter grid (Section 3)", [Note("No grid sweep in this study.")], anchor="grid")]
    series = table1.series_of(g)
    fig4 = grid.mean_reward_vs_sim_time(g, series)
    blocks: list[Block] = [table1.table1_vs_paper(g) or Note("No finished grid trials yet."),
                           table1.table1_vs_paper_figure(g) or Note("Table 1 has no measured percentage yet (n/a)."),
                           fig4 or Note("Fig. 4: no finished trial has a metric yet (it needs 100 episodes)."),
                           Note("Fig. 4: the paper publishes it as a plot only, so ours is shown without its values.")]
    surfaces: list[Block] = []
    for suffix, part in split_views(g, split_columns(g)):
        fig = grid.reward_surfaces(part, suffix, paper_values.TABLE1_THRESHOLD)
        if fig is not None:
            surfaces.append(fig)
    return [Section("Membrane-parameter grid (Section 3: Table 1, Fig. 4)", blocks, anchor="grid"),
            Section("Reward surfaces (Fig. 3)", surfaces or [Note("Fig. 3: no finished trial has a metric yet.")],
                    anchor="fig3", intro=fig3_intro(g, paper_values.TABLE1_THRESHOLD))]


# --- Section 4: TD3 ---------------------------------------------------------------------------

def study_envs(trials: pd.DataFrame) -> list[str]:
    """Our environments, in the paper's order (Ant, HalfCheetah, Hopper, Pendulum), then any others."""
    envs = list(trials["env_id"].dropna().unique())
    order = {name: i for i, name in enumerate(paper_values.TD3_ENVS)}
    return sorted(envs, key=lambda e: (order.get(paper_values.env_name(e), len(order)), e))


def _rows_per_env(trials: pd.DataFrame) -> list[tuple[str, str | None]]:
    """(paper env name, our env id or None): the paper's four rows, then environments it did not run."""
    ours = {paper_values.env_name(e): e for e in study_envs(trials)}
    rows = [(name, ours.get(name)) for name in paper_values.TD3_ENVS]
    return rows + [(name, e) for name, e in ours.items() if name not in paper_values.TD3_ENVS]


def table3_vs_paper(trials: pd.DataFrame, a: str = "snn-uniform", b: str = "snn-random") -> Table:
    """Table 3 with a row per environment: our paired t-test beside the paper's t (every p < 0.001)."""
    tests = {r.env_id: r for r in stats.paired_training_ttest(trials, a, b)}
    rows = []
    for name, env in _rows_per_env(trials):
        paper_t = paper_values.TABLE3_T.get(name)
        paper = (f"t = {paper_t:.2f}, p < {paper_values.TABLE3_P_BELOW:g}" if paper_t is not None else NOT_PUBLISHED)
        r = tests.get(env) if env else None
        if r is None:
            why = "no TD3 sweep of this environment in the study" if env is None else f"no {a} / {b} trials"
            ours, pairs, dt = Cell("not run", title=why), "–", "–"
        else:
            ours, pairs = td3.ttest_cell(r), f"{r.n_pairs} ({r.n_seeds_a} / {r.n_seeds_b} seeds)"
            dt = _diff(None if r.reason else r.t, paper_t)
        rows.append([Cell(env or "–"), Cell(paper_values.PAPER_ENV_IDS.get(name, "–")), ours,
                     Cell(pairs, numeric=True), Cell(paper), Cell(dt, numeric=True)])
    return Table(["environment (ours)", "paper's environment", "ours", "pairs (episodes)", PAPER_HEAD, "Δ t"], rows,
                 caption=f"Table 3 · dependent t-test for paired samples, {a} vs {b} training rewards",
                 note="t < 0: uniform membranes earned less than randomised ones, the paper's sign. Our pairing is "
                      "stated on each sweep's page (the paper does not say how it paired episodes). Paper: "
                      f"{paper_values.CITATION}, Table 3.")


def table4_vs_paper(trials: pd.DataFrame, variants: Sequence[str] = ("snn-uniform", "snn-random")) -> Table:
    """Table 4 with a row per environment: firing rates of hidden layers 1 and 2, the paper's beside ours
    per spiking variant (the paper does not say which variant its Table 4 measured), with the difference."""
    f = stats.firing_rate_table(trials)
    rows = []
    for name, env in _rows_per_env(trials):
        paper = paper_values.TABLE4.get(name)
        row: list = [Cell(env or "–"), Cell(paper_values.PAPER_ENV_IDS.get(name, "–"))]
        for layer in (0, 1):
            p = paper[layer] if paper else None
            row.append(Cell(_pct(p) if p is not None else NOT_PUBLISHED, numeric=True))
            for v in variants:
                hit = f[(f["env_id"] == env) & (f["variant"] == v)] if env else f.iloc[0:0]
                col = ("l1_mean", "l2_mean")[layer]
                ours = 100 * float(hit.iloc[0][col]) if len(hit) and pd.notna(hit.iloc[0][col]) else None
                text = "not run" if ours is None else f"{ours:.2f}% ({_diff(ours, p)})" if p is not None else _pct(ours)
                row.append(Cell(text, numeric=True, title=f"{int(hit.iloc[0]['n'])} seed(s)" if len(hit) else None))
        rows.append(row)
    cols = ["environment (ours)", "paper's environment"]
    for layer in ("hidden layer 1", "hidden layer 2"):
        cols += [f"{layer}: {PAPER_HEAD}"] + [f"{layer}: {v}" for v in variants]
    return Table(cols, rows, caption="Table 4 · average firing rates in the hidden layers, ours (Δ to the paper, "
                                     "percentage points) and the paper's",
                 note="Ours: spikes per neuron and simulation step over the final evaluation episodes, mean over "
                      f"seeds. The paper measured over 100 evaluation episodes. Paper: {paper_values.CITATION}, "
                      "Table 4.")


def td3_sections(trials: pd.DataFrame) -> list[Section]:
    t = trials[trials["kind"] == "td3"]
    if t.empty:
        return [Section("TD3: ANN vs spiking actors (Section 4)", [Note("No TD3 sweep in this study.")],
                        anchor="td3")]
    fig5 = td3.learning_curve_panels(t, study_envs(t))
    return [
        Section("Learning curves (Fig. 5)", [fig5 or Note("No learning curve recorded yet."),
                                             Note("Fig. 5: the paper publishes it as plots only, so ours is shown "
                                                  "without its values.")], anchor="fig5"),
        Section("Uniform vs randomised membranes (Table 3)", [table3_vs_paper(t)], anchor="table3"),
        Section("Firing rates (Table 4)", [table4_vs_paper(t)], anchor="table4"),
    ]


# --- the emulator -------------------------------------------------------------------------------

def emulator_sections(trials: pd.DataFrame) -> list[Section]:
    scored = emulator.scored_trials(trials)
    if scored.empty:
        return [Section("Neuromorphic emulator", [Note("No trial of this study has an emulator score.")],
                        anchor="emulator")]
    blocks = [*emulator.silent_notes(scored), emulator.emulator_table(scored),
              *[f for f in (emulator.float_vs_emulated(scored), emulator.energy_figure(scored)) if f is not None]]
    return [Section("Neuromorphic emulator", blocks, anchor="emulator")]


# --- the page -----------------------------------------------------------------------------------

@dataclass
class StudyData:
    name: str
    sweeps: pd.DataFrame  # load_sweeps rows of the members, in the order given
    trials: pd.DataFrame  # every member's trials, with the member's `kind`
    counts: dict[str, dict[str, int]] = field(default_factory=dict)
    rendered: set[str] = field(default_factory=set)  # members whose own page exists (for links)


def members_section(data: StudyData) -> Section:
    rows = []
    for _, s in data.sweeps.iterrows():
        name = str(s["sweep"])
        t = data.trials[data.trials["sweep"] == name]
        total = int(s.get("trials") or len(t))
        use = stats.time_use(t)
        rows.append([Cell(name, href=f"../../{name}/index.html" if name in data.rendered else None),
                     Cell(str(s["kind"])), Cell(", ".join(sorted(t["env_id"].dropna().unique())) or "–"),
                     Cell(str(s["status"])), Cell(status_line(data.counts.get(name, {}), total)),
                     Cell(fmt_duration(use.wall_s), numeric=True), Cell(fmt_duration(use.busy_s), numeric=True)])
    return Section("Sweeps in this study", [Table(["sweep", "kind", "environment(s)", "status", "trials", "wall time",
                                                   "busy time (cores)"], rows),
                                            Note(f"Published values: {paper_values.CITATION}.")], anchor="sweeps")


def study_sections(data: StudyData) -> list[Section]:
    return [members_section(data), *grid_sections(data.trials), *td3_sections(data.trials),
            *emulator_sections(data.trials)]


def build_study_page(data: StudyData, sections: list[Section] | None = None) -> str:
    return render_page(f"{data.name} · study of {len(data.sweeps)} sweep(s)", sections or study_sections(data),
                       plotly_src=f"../../{PLOTLY_JS}", subtitle="ours beside the paper's published values",
                       links=[("← all sweeps", "../../index.html")])


def resolve_members(known: Sequence[str], patterns: Sequence[str]) -> list[str]:
    """The sweeps named (a shell pattern such as 'td3-*' picks every match), in order, each once."""
    if not patterns:
        raise UserError("a study needs at least one sweep: snnsweep report --study NAME SWEEP [SWEEP...]")
    out: list[str] = []
    for p in patterns:
        hits = [k for k in known if fnmatch.fnmatchcase(k, p)] if any(ch in p for ch in "*?[") else (
            [p] if p in known else [])
        if not hits:
            raise UserError(f"no sweep named {p!r} (known: {', '.join(known) or 'none'})")
        out += [h for h in hits if h not in out]
    return out


def load_study(db_url: str | None, name: str, patterns: Sequence[str]) -> StudyData:
    from snnsweep import results
    from snnsweep.results.engine import resolve_url

    engine = results.connect_readonly(resolve_url(db_url))
    try:
        sweeps = results.load_sweeps(engine)
        members = resolve_members(list(sweeps["sweep"]), patterns)
        frames = []
        for m in members:
            t = results.load_trials(engine, m)
            frames.append(t.assign(kind=str(sweeps.loc[sweeps["sweep"] == m, "kind"].iloc[0])))
        counts = queries.status_counts(engine)
    finally:
        engine.dispose()
    chosen = sweeps.set_index("sweep").loc[members].reset_index()
    trials = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()
    return StudyData(name=name, sweeps=chosen, trials=trials, counts=counts)


def render_study(db_url: str | None, name: str, patterns: Sequence[str], out_dir: str | Path = "dashboards", *,
                 images: bool = False, browser: str | None = None) -> Path:
    """Render the member sweeps' pages and the study page `<out>/studies/<name>/index.html` (and the
    study's figures as PNG and SVG in its images/ folder with `images`); returns the study page's path."""
    out = Path(out_dir)
    check_sweep_name(name, out / STUDIES)
    if images:
        from snnsweep.dashboards.images import find_browser

        browser = find_browser(browser)
    data = load_study(db_url, name, patterns)
    for m in data.sweeps["sweep"]:
        if SWEEP_NAME.match(m):
            render_sweep(db_url, m, out, index=False)
            data.rendered.add(m)
    sections = study_sections(data)
    folder = out / STUDIES / name
    if images:
        from snnsweep.dashboards.images import write_page_images

        write_page_images(figures_of(sections), folder / "images", browser=browser)
    ensure_plotly_js(out)
    target = folder / "index.html"
    write_atomic(target, build_study_page(data, sections))
    render_index(db_url, out)
    return target
