"""Table 1 beside the paper's: per simulation time the share of parameter combinations that solve the task,
ours and the paper's per encoding, the difference with its 95% confidence interval, and the grid size of
each side. The study page shows every simulation time the paper has; a sweep page the ones it ran.

Pure functions of a trials frame (load_trials rows, with a `sweep` column when several sweeps are read
together, which then names the sweep in each cell's tooltip).
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pandas as pd
import plotly.graph_objects as go

from snnsweep.dashboards import grid, paper_values, stats, style
from snnsweep.dashboards.page import Cell, Table

Z95 = 1.959964  # two-sided 95% of the normal distribution
ROW_SPLITS = ("timing", "env_id")  # besides T, what makes a row of its own when it varies
SPLIT_NAMES = {"timing": "training timing", "env_id": "environment"}
SERIES_SYMBOLS = ("circle", "square", "triangle-up", "x", "star")


def row_splits(trials: pd.DataFrame) -> list[str]:
    return [c for c in ROW_SPLITS if c in trials and trials[c].dropna().nunique() > 1]


def _pct(v) -> str:
    return "–" if v is None or pd.isna(v) else f"{v:.2f}%"


def difference_ci(ours: float, n_ours: int, paper: float, n_paper: int) -> tuple[float, float, float]:
    """ours − paper in percentage points with a 95% interval: both shares are binomial samples of their grids
    (one seed per combination), so the variances add (Wald)."""
    p, q = ours / 100.0, paper / 100.0
    se = math.sqrt(p * (1 - p) / n_ours + q * (1 - q) / n_paper) * 100.0
    d = ours - paper
    return d, d - Z95 * se, d + Z95 * se


def _paper_for(trials: pd.DataFrame) -> bool:
    """The paper's Table 1 is CartPole-v0's: compare only trials of that environment."""
    envs = set(trials["env_id"].dropna().unique()) if "env_id" in trials else set()
    return envs == {paper_values.TABLE1_ENV}


def _sweeps(trials: pd.DataFrame) -> str:
    return ", ".join(sorted(trials["sweep"].dropna().unique())) if "sweep" in trials else ""


def table1_vs_paper(trials: pd.DataFrame, *, all_times: bool = True) -> Table | None:
    """One row per simulation time (and training timing or environment, where they vary): per encoding ours,
    the paper's and the difference with its 95% interval, then both grid sizes. `all_times`: also the
    paper's simulation times that these trials did not run ("not run")."""
    splits = row_splits(trials)
    c = stats.crossing_counts(trials, ["encoding", *splits])
    if c.empty:
        return None
    c["encoding"] = c["series"].str.split(" · ").str[0]
    c["rest"] = [s.split(" · ", 1)[1] if " · " in s else "" for s in c["series"]]
    compare = _paper_for(trials)
    encs = grid.encodings_of(trials)
    rests = sorted(c["rest"].unique())
    times = sorted(set(int(t) for t in c["sim_time"]) | (set(paper_values.TABLE1) if all_times and compare else set()))
    done = stats.add_series(trials[trials["status"].isin(stats.FINISHED)], splits)
    if not splits:
        done["series"] = ""
    rows, ours_values = [], {e: [] for e in encs}
    for t in times:
        for rest in rests:
            row: list = [Cell(str(t), numeric=True)] + ([Cell(rest or "–")] if splits else [])
            sizes = []
            for enc in encs:
                paper = paper_values.table1(t, enc) if compare else None
                hit = c[(c["sim_time"] == t) & (c["encoding"] == enc) & (c["rest"] == rest)]
                members = done[(done["sim_time"] == t) & (done["encoding"] == enc) & (done["series"] == rest)]
                if hit.empty:
                    row += [Cell("not run", numeric=True), Cell(_pct(paper), numeric=True), Cell("–", numeric=True)]
                    continue
                h = hit.iloc[0]
                cell = grid.crossing_cell(h)
                if _sweeps(members):
                    cell.title = f"{cell.title}; sweep: {_sweeps(members)}"
                row.append(cell)
                ours_values[enc].append((len(rows), len(row) - 1, h["percent"]))
                row.append(Cell(_pct(paper), numeric=True))
                if paper is None or pd.isna(h["percent"]):
                    row.append(Cell("–", numeric=True))
                else:
                    d, lo, hi = difference_ci(float(h["percent"]), int(h["total"]), paper, paper_values.TABLE1_GRID)
                    row.append(Cell(f"{d:+.2f} [{lo:+.1f}, {hi:+.1f}]", numeric=True,
                                    title="ours − paper in percentage points, 95% confidence interval"))
                sizes.append(str(int(h["total"])))
            row.append(Cell(" / ".join(dict.fromkeys(sizes)) or "–", numeric=True))
            if compare:
                row.append(Cell(paper_values.TABLE1_GRID_TEXT, numeric=True))
            rows.append(row)
    _bold_best(rows, ours_values)
    columns = ["simulation time"] + ([" · ".join(SPLIT_NAMES[s] for s in splits)] if splits else [])
    for enc in encs:
        columns += [f"{enc}: ours", f"{enc}: paper", f"{enc}: Δ points [95% CI]"]
    columns.append("combinations (ours)")
    if compare:
        columns.append("combinations (paper)")
    envs = ", ".join(sorted(trials["env_id"].dropna().unique()))
    na = f" n/a: {grid.no_metric_reason(trials)}." if c["percent"].isna().any() else ""
    paper_note = (f" Paper: {paper_values.CITATION}, Table 1 ({paper_values.TABLE1_ENV}, reward ≥ "
                  f"{paper_values.TABLE1_THRESHOLD:g}, 1,000 episodes); it does not state its grid, and every "
                  f"published share is a whole number of {paper_values.TABLE1_GRID} combinations. The interval "
                  "treats both shares as binomial samples of their grids (one seed per combination)."
                  if compare else " The paper's Table 1 is CartPole-v0's, so no paper values here.")
    return Table(columns, rows,
                 caption=f"Table 1 · % of parameter combinations that solve the task (ours: {envs})",
                 note="Failed trials count as not solved; pending and running ones are left out. Hover a cell "
                      "for counts and the sweep. Bold: our highest per column, where a column has several values."
                      f"{paper_note}{na}")


def _bold_best(rows: list[list[Cell]], values: dict[str, list[tuple[int, int, float]]]) -> None:
    for cells in values.values():
        measured = [(r, k, v) for r, k, v in cells if pd.notna(v)]
        if len(measured) < 2:
            continue  # one value is no ranking
        best = max(v for _, _, v in measured)
        if best <= 0:
            continue
        for r, k, v in measured:
            if v == best:
                rows[r][k].best = True


def table1_vs_paper_figure(trials: pd.DataFrame) -> go.Figure | None:
    """Table 1 as a figure: % solved against simulation time, ours solid and the paper's dashed, one colour per
    encoding (the colours of Fig. 4; a marker shape per timing or environment of ours within it)."""
    splits = row_splits(trials)
    c = stats.crossing_counts(trials, ["encoding", *splits])
    if c.empty or c["percent"].notna().sum() == 0:
        return None
    c["encoding"] = c["series"].str.split(" · ").str[0]
    compare = _paper_for(trials)
    fig = go.Figure()
    for i, enc in enumerate(grid.encodings_of(trials)):
        colour = style.encoding_colour(enc, i)
        if compare and enc in grid.ENCODINGS:
            ts = sorted(paper_values.TABLE1)
            fig.add_trace(go.Scatter(x=ts, y=[paper_values.TABLE1[t][enc] for t in ts], mode="lines+markers",
                                     name=f"paper · {enc}", line={"color": colour, "dash": "dash"},
                                     marker={"symbol": "diamond-open", "size": 9},
                                     hovertemplate=f"paper · {enc}<br>T = %{{x}}<br>%{{y:.2f}}%<extra></extra>"))
        for k, s in enumerate(grid.series_order(c.loc[c["encoding"] == enc, "series"].unique())):
            g = c[(c["series"] == s) & c["percent"].notna()]
            fig.add_trace(go.Scatter(x=g["sim_time"], y=g["percent"], mode="lines+markers", name=f"ours · {s}",
                                     line={"color": colour}, marker={"symbol": SERIES_SYMBOLS[k % len(SERIES_SYMBOLS)],
                                                                     "size": 8},
                                     customdata=np.stack([g["solved"], g["total"]], axis=1),
                                     hovertemplate=f"ours · {s}<br>T = %{{x}}<br>%{{y:.2f}}% "
                                                   "(%{customdata[0]} of %{customdata[1]})<extra></extra>"))
    fig.update_xaxes(title_text=style.SIM_TIME, dtick=1)
    fig.update_yaxes(title_text="parameter combinations that solve the task (%)", rangemode="tozero")
    return style.finish(fig, "Table 1 as a figure · reward-threshold crossings vs simulation time, ours and the paper's")


def series_of(trials: pd.DataFrame) -> Sequence[str]:
    """The series of Fig. 4 beside Table 1: the encoding, and the training timing or environment where they vary
    (never the sweep: two sweeps of one plane each are one line across their simulation times)."""
    return ["encoding", *row_splits(trials)]
