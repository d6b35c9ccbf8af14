"""Figures and tables of a membrane-parameter grid sweep (the paper's Section 3).

Fig. 3: reward surfaces over decay (alpha = beta) and threshold, one per simulation time
(a slider picks it), one- and two-neuron encodings side by side. Fig. 4: mean reward over all
parameter combinations against simulation time. Table 1: percentage of combinations that
solve the task. Plus heatmaps of the metric, learning speed and firing rate, and the best
configurations. Each builder is a pure function of a trials frame; None means nothing to show.
"""
from __future__ import annotations

from collections import namedtuple
from collections.abc import Sequence

import numpy as np
import pandas as pd
import plotly.graph_objects as go
from plotly.subplots import make_subplots

from snnsweep.dashboards import stats, style
from snnsweep.dashboards.page import Cell, Table
from snnsweep.params import ENCODINGS  # in the table's order: the paper's one-neuron first
from snnsweep.results.queries import best_configurations

ENCODING_TITLES = {"one-neuron": "(A) one-neuron encoding", "two-neuron": "(B) two-neuron encoding"}


def encodings_of(trials: pd.DataFrame) -> list[str]:
    present = list(dict.fromkeys(trials["encoding"].dropna()))
    return [e for e in ENCODINGS if e in present] + sorted(e for e in present if e not in ENCODINGS)


def series_order(labels) -> list[str]:
    """Series labels with the one-neuron encoding first, as in the paper's tables."""
    def key(s: str):
        return next((i for i, e in enumerate(ENCODINGS) if s.startswith(e)), len(ENCODINGS)), s
    return sorted(labels, key=key)


def _fmt(v, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and np.isnan(v)):
        return "–"
    return f"{v:.{digits}g}" if isinstance(v, float) else str(v)


# what a cell's hover needs of a trial (also the columns read from the frame)
_Row = namedtuple("_Row", ["threshold", "alpha", "sim_time", "encoding", "status", "metric", "solved",
                           "episodes_to_solve", "firing_rate_l1", "firing_rate_l2"])


def cell_hover(trials: pd.DataFrame, decays, thresholds) -> np.ndarray:
    """Hover text per grid cell [threshold, decay]: the parameters and what the cell's trials reached."""
    text = np.full((len(thresholds), len(decays)), "", dtype=object)
    ti = {v: i for i, v in enumerate(thresholds)}
    di = {v: i for i, v in enumerate(decays)}
    cells: dict[tuple, list] = {}
    columns = [trials[c].tolist() for c in _Row._fields]  # plain Python: pandas per row or per cell is slow
    for vals in zip(*columns):
        r = _Row(*vals)
        cells.setdefault((r.threshold, r.alpha), []).append(r)
    for (th, a), rows in cells.items():
        done = [r for r in rows if pd.notna(r.metric)]
        solved = sum(1 for r in done if r.solved is True)
        ets = [int(r.episodes_to_solve) for r in done if pd.notna(r.episodes_to_solve)]
        lines = [f"α = β = {a:g}, θ = {th:g}", f"T = {int(rows[0].sim_time)}, {rows[0].encoding}",
                 f"reward (max 100-ep. avg): {_fmt(_mean(r.metric for r in done), 4)}",
                 f"solved: {solved}/{len(done)} seed(s)" + (f", first at episode {min(ets)}" if ets else "")]
        f1, f2 = _mean(r.firing_rate_l1 for r in done), _mean(r.firing_rate_l2 for r in done)
        if f1 is not None or f2 is not None:
            lines.append(f"firing rate L1/L2: {_fmt(_pct(f1), 3)}% / {_fmt(_pct(f2), 3)}%")
        if len(rows) > len(done):
            open_ = ", ".join(sorted({str(r.status) for r in rows if pd.isna(r.metric)}))
            lines.append(f"{len(rows) - len(done)} trial(s) without result ({open_})")
        text[ti[th], di[a]] = "<br>".join(lines)
    return text


def _mean(values) -> float | None:
    v = [float(x) for x in values if pd.notna(x)]
    return sum(v) / len(v) if v else None


def _pct(v: float | None) -> float | None:
    return None if v is None else 100.0 * v


# how a grid cell without a metric is marked, in Fig. 3 and the heatmaps: (symbol, colour, legend)
STATE_MARKERS = {
    stats.CELL_FAILED: ("x", "#b3261e", "failed"),
    stats.CELL_OPEN: ("circle-open", "#6b7280", "not run yet (pending or running)"),
    stats.CELL_NO_METRIC: ("diamond-open", "#a15c00", "no metric (run shorter than 100 episodes)"),
}


def _spans_a_plane(x: np.ndarray, y: np.ndarray) -> bool:
    """At least three points, not all on one line: a triangulation exists."""
    if x.size < 3:
        return False
    return np.linalg.matrix_rank(np.stack([x - x[0], y - y[0]])) == 2


def reward_surfaces(trials: pd.DataFrame, title_suffix: str = "", solved_level: float | None = None) -> go.Figure | None:
    """Fig. 3: per simulation time a surface z = metric(decay, threshold), one scene per encoding.

    All simulation times are traces of one figure and a slider shows one at a time: a browser
    allows only ~16 WebGL contexts per page, one per 3D scene, so one figure per (T, encoding)
    would not draw on a full grid. The z range is shared by all surfaces so heights compare. A
    complete plane is a surface; a plane with holes (failed or pending cells) is a triangulated
    mesh through its measured cells, and the holes are marked on the floor of the scene by why
    they are empty. `solved_level` (the reward threshold) is drawn as a translucent plane.
    """
    trials = trials[trials["alpha"].notna() & trials["threshold"].notna()]
    if trials["metric"].notna().sum() == 0:
        return None
    encs = encodings_of(trials)
    times = sorted(int(t) for t in trials["sim_time"].dropna().unique())
    zmin, zmax = float(trials["metric"].min()), float(trials["metric"].max())
    if solved_level is not None:
        zmin, zmax = min(zmin, solved_level), max(zmax, solved_level)
    if zmax == zmin:
        zmax = zmin + 1.0
    fig = make_subplots(rows=1, cols=len(encs), specs=[[{"type": "scene"}] * len(encs)],
                        subplot_titles=[ENCODING_TITLES.get(e, e) for e in encs], horizontal_spacing=0.02)
    owner = []  # sim time of each trace, for the slider

    def add(trace, t: int, col: int) -> None:
        trace.meta = f"T={t} · {encs[col - 1]}"  # which slice a trace belongs to (legend names are shared)
        fig.add_trace(trace, row=1, col=col)
        owner.append(t)

    for j, t in enumerate(times):
        legend_done: set[str] = set()  # one legend entry per kind of trace and simulation time

        def first(kind: str) -> bool:
            new = kind not in legend_done
            legend_done.add(kind)
            return new

        for i, enc in enumerate(encs):
            sl = trials[(trials["sim_time"] == t) & (trials["encoding"] == enc)]
            if sl.empty:
                continue
            decays, thresholds, z = stats.grid_matrix(sl)
            text = cell_hover(sl, decays, thresholds)
            name = f"T={t} · {enc}"
            xx, yy = np.meshgrid(decays, thresholds)
            has = ~np.isnan(z.ravel())
            x, y, zz = xx.ravel()[has], yy.ravel()[has], z.ravel()[has]
            common = dict(visible=(j == 0), hovertemplate="%{text}<extra></extra>")
            if has.all() and decays.size >= 2 and thresholds.size >= 2:
                add(go.Surface(x=decays, y=thresholds, z=z, text=text, name=name, coloraxis="coloraxis", **common),
                    t, i + 1)
            elif _spans_a_plane(x, y):
                add(go.Mesh3d(x=x, y=y, z=zz, intensity=zz, text=text.ravel()[has], name=name, delaunayaxis="z",
                              coloraxis="coloraxis", flatshading=False, **common), t, i + 1)
            # the measured points on top: they carry the hover of a one-dimensional slice
            add(go.Scatter3d(x=x, y=y, z=zz, text=text.ravel()[has], mode="markers", name=f"{name} points",
                             showlegend=False, marker={"size": 3.5, "color": zz, "coloraxis": "coloraxis",
                                                       "line": {"width": 0.5, "color": "#1d2433"}}, **common),
                t, i + 1)
            state = stats.cell_states(sl, decays, thresholds).ravel()
            for kind, (symbol, colour, label) in STATE_MARKERS.items():
                at = state == kind
                if at.any():
                    add(go.Scatter3d(x=xx.ravel()[at], y=yy.ravel()[at], z=np.full(int(at.sum()), zmin),
                                     text=text.ravel()[at], mode="markers", name=label, legendgroup=kind,
                                     showlegend=first(kind), marker={"size": 7, "symbol": symbol, "color": colour},
                                     **common), t, i + 1)
            if solved_level is not None and decays.size >= 2 and thresholds.size >= 2:
                add(go.Surface(x=[decays[0], decays[-1]], y=[thresholds[0], thresholds[-1]],
                               z=[[solved_level] * 2] * 2, name=f"solved level (reward {solved_level:g})",
                               colorscale=[[0, "#ef553b"], [1, "#ef553b"]], showscale=False, opacity=0.25,
                               hoverinfo="skip", legendgroup="solved", showlegend=first("solved"),
                               visible=(j == 0)), t, i + 1)
    steps = [
        {"label": f"T={t}", "method": "update",
         "args": [{"visible": [o == t for o in owner]}, {"title.text": _surface_title(t, title_suffix)}]}
        for t in times
    ]
    axis = {"xaxis_title": style.DECAY, "yaxis_title": style.THRESHOLD, "zaxis_title": "reward",
            "zaxis_range": [zmin, zmax], "camera": {"eye": {"x": -1.6, "y": -1.6, "z": 1.0}}}
    for i in range(len(encs)):
        fig.update_layout({f"scene{i + 1 if i else ''}": axis})
    fig.update_layout(
        coloraxis={"colorscale": style.COLOURSCALE, "cmin": zmin, "cmax": zmax,
                   "colorbar": {"title": {"text": "reward"}, "len": 0.75}},
        # a slider only where there is something to pick
        sliders=[{"active": 0, "steps": steps, "currentvalue": {"prefix": "simulation time: "},
                  "y": -0.06, "pad": {"t": 10}}] if len(times) > 1 else [],
        legend={"orientation": "h", "x": 0, "y": 0.0, "yanchor": "top"},
    )
    return style.finish(fig, _surface_title(times[0], title_suffix), height=660,
                        margin={"l": 10, "r": 10, "t": 80, "b": 110 if len(times) > 1 else 40})


def _surface_title(t: int, suffix: str) -> str:
    return f"Fig. 3 · reward over decay and threshold, T = {t}{suffix}"


def mean_reward_vs_sim_time(trials: pd.DataFrame, series_cols: Sequence[str] = ("encoding",),
                            title_suffix: str = "") -> go.Figure | None:
    """Fig. 4: mean metric over all parameter combinations per simulation time, a line per series in its
    encoding's colour (a dash per timing or environment within it), with the FIG4_BAND percentile band."""
    m = stats.mean_metric_by_sim_time(trials, series_cols)
    if m.empty:
        return None
    lo_q, hi_q = (f"{q:g}" for q in stats.FIG4_BAND)
    fig = go.Figure()
    dashes = ("solid", "dot", "dash", "dashdot")
    encs = encodings_of(trials)
    seen: dict[str, int] = {}
    for name in series_order(m["series"].unique()):
        g = m[m["series"] == name].sort_values("sim_time")
        enc = name.split(" · ")[0]
        colour = style.encoding_colour(enc, encs.index(enc) if enc in encs else 0)
        dash = dashes[seen.setdefault(enc, 0) % len(dashes)]
        seen[enc] += 1
        x = list(g["sim_time"])
        band = f"{name}: {lo_q}th–{hi_q}th percentile"
        if len(x) > 1:
            fig.add_trace(go.Scatter(x=x + x[::-1], y=list(g["hi"]) + list(g["lo"])[::-1], mode="lines", fill="toself",
                                     fillcolor=colour, opacity=0.18, line={"width": 0}, hoverinfo="skip",
                                     legendgroup=name, name=band))
        fig.add_trace(go.Scatter(
            x=x, y=g["mean"], name=f"{name}: mean" if len(x) > 1 else f"{name}: mean, bar: {lo_q}th–{hi_q}th "
                                                                       "percentile",
            mode="lines+markers", legendgroup=name, line={"color": colour, "dash": dash},
            # one simulation time has no band to fill: the same percentiles as a bar
            error_y=None if len(x) > 1 else {"type": "data", "symmetric": False, "array": g["hi"] - g["mean"],
                                             "arrayminus": g["mean"] - g["lo"], "color": colour},
            customdata=np.stack([g["lo"], g["hi"], g["n"]], axis=1),
            hovertemplate=f"{name}<br>T = %{{x}}<br>mean reward %{{y:.2f}}<br>{lo_q}th–{hi_q}th percentile "
                          "%{customdata[0]:.2f} – %{customdata[1]:.2f}<br>over %{customdata[2]} combinations"
                          "<extra></extra>",
        ))
    fig.update_xaxes(title_text=style.SIM_TIME, dtick=1)
    fig.update_yaxes(title_text="mean " + style.METRIC)
    return style.finish(fig, "Fig. 4 · mean reward over all parameter combinations vs simulation time" + title_suffix,
                        legend={"title": {"text": "encoding"}})


def longest_run(trials: pd.DataFrame) -> int:
    """The most training episodes any trial of the frame recorded."""
    return max((len(r) for r in trials["returns"] if r is not None), default=0) if "returns" in trials else 0


def no_metric_reason(trials: pd.DataFrame) -> str:
    return (f"no finished trial here has a metric: it is the best 100-episode average, and the longest run "
            f"recorded {longest_run(trials)} episodes")


def crossing_cell(h: pd.Series, best: bool = False) -> Cell:
    """One Table 1 percentage, "n/a" (with the reason) where no trial of the cell could be judged."""
    if pd.isna(h["percent"]):
        return Cell("n/a", numeric=True, title=f"{int(h['unmeasured'])} completed trial(s) without a metric "
                                                "(fewer than 100 episodes)")
    extra = f"; {int(h['unmeasured'])} without a metric left out" if h["unmeasured"] else ""
    return Cell(f"{h['percent']:.2f}%", best=best, numeric=True,
                title=f"{int(h['solved'])} of {int(h['total'])} finished combinations solved{extra}")


HEATMAP_VALUES = {
    "metric": ("reward (max 100-episode average)", "reward", 1.0, "Viridis"),
    "episodes_to_solve": ("learning speed: episodes until solved (blank: not solved)", "episodes", 1.0, "Viridis_r"),
    "firing_rate": ("mean firing rate of the hidden layers", "% firing", 100.0, "Magma"),
    "retention": ("emulator retention (emulated / float return)", "retention", 1.0, style.RETENTION_SCALE),
    "emulated_return_mean": ("emulated return (mean over episodes)", "emulated return", 1.0, "Viridis"),
}


MAX_TICKS = 12  # up to this many grid values, every measured value gets its tick (and no others)


def metric_heatmaps(trials: pd.DataFrame, value: str = "metric", title_suffix: str = "") -> go.Figure | None:
    """Heatmaps of one value over (decay, threshold): a row per encoding, a column per simulation time.

    Cells without a metric are marked by why (failed, not run yet, run too short) instead of all
    being the same blank; the axes tick the measured values only, so one measured threshold reads
    as one value rather than an axis from 0 to 1.
    """
    title, unit, scale, scale_name = HEATMAP_VALUES[value]
    trials = trials[trials["alpha"].notna() & trials["threshold"].notna()].copy()
    if value == "firing_rate":
        trials["firing_rate"] = trials[["firing_rate_l1", "firing_rate_l2"]].mean(axis=1)
    trials[value] = pd.to_numeric(trials[value], errors="coerce") * scale
    if trials[value].notna().sum() == 0:
        return None
    encs = encodings_of(trials)
    times = sorted(int(t) for t in trials["sim_time"].dropna().unique())
    fig = make_subplots(rows=len(encs), cols=len(times), shared_xaxes=True, shared_yaxes=True,
                        subplot_titles=[f"T={t} · {e}" for e in encs for t in times],
                        horizontal_spacing=0.012, vertical_spacing=0.09)
    in_legend: set[str] = set()
    for r, enc in enumerate(encs):
        for c, t in enumerate(times):
            sl = trials[(trials["sim_time"] == t) & (trials["encoding"] == enc)]
            if sl.empty:
                continue
            decays, thresholds, z = stats.grid_matrix(sl, value)
            text = cell_hover(sl, decays, thresholds)
            fig.add_trace(go.Heatmap(x=decays, y=thresholds, z=z, text=text, coloraxis="coloraxis", name=f"T={t} · {enc}",
                                     hovertemplate=f"%{{text}}<br>{unit}: %{{z:.4g}}<extra></extra>"),
                          row=r + 1, col=c + 1)
            state = stats.cell_states(sl, decays, thresholds)
            xx, yy = np.meshgrid(decays, thresholds)
            for kind, (symbol, colour, label) in STATE_MARKERS.items():
                at = state == kind
                if at.any():
                    fig.add_trace(go.Scatter(x=xx[at], y=yy[at], text=text[at], mode="markers", name=label,
                                             legendgroup=kind, showlegend=kind not in in_legend,
                                             marker={"symbol": symbol, "color": colour, "size": 11,
                                                     "line": {"width": 2, "color": colour}},
                                             hovertemplate="%{text}<extra>" + label + "</extra>"),
                                  row=r + 1, col=c + 1)
                    in_legend.add(kind)
    values = {"x": np.sort(trials["alpha"].unique()), "y": np.sort(trials["threshold"].unique())}
    for c in range(len(times)):
        fig.update_xaxes(title_text="decay α=β" if len(times) > 4 else style.DECAY, row=len(encs), col=c + 1)
    for r in range(len(encs)):
        fig.update_yaxes(title_text=style.THRESHOLD, row=r + 1, col=1)
    for axis, update in (("x", fig.update_xaxes), ("y", fig.update_yaxes)):
        v = values[axis]
        if v.size <= MAX_TICKS:
            update(tickmode="array", tickvals=list(v), ticktext=[f"{x:g}" for x in v])
    colours = scale_name if isinstance(scale_name, dict) else {"colorscale": scale_name}
    fig.update_layout(coloraxis={**colours, "colorbar": {"title": {"text": unit}}},
                      legend={"orientation": "h", "x": 1, "y": 1.09, "yanchor": "bottom", "xanchor": "right"})
    fig.update_annotations(font_size=style.SUBPLOT_TITLE_PX)
    return style.finish(fig, f"Heatmaps · {title}{title_suffix}", height=260 + 230 * len(encs),
                        margin={"l": 60, "r": 30, "t": 110, "b": 55})


TOP_COLUMNS = [
    ("trial id", "trial_id"), ("Optuna trial", "optuna_trial"), ("variant", "variant"), ("T", "sim_time"),
    ("encoding", "encoding"), ("α", "alpha"), ("β", "beta"), ("θ", "threshold"), ("σ", "sigma"), ("timing", "timing"),
    ("seed", "seed"), ("reward", "metric"), ("solved", "solved"), ("episodes to solve", "episodes_to_solve"),
    ("firing L1 %", "firing_rate_l1"), ("firing L2 %", "firing_rate_l2"),
]


def optuna_numbers(trials: pd.DataFrame) -> pd.Series:
    """The Optuna trial number of each row (Optuna's figures count 0, 1, ...; our ids are the database's)."""
    return trials["extra"].map(lambda e: (e or {}).get("optuna_trial") if isinstance(e, dict) else None)


def top_table(trials: pd.DataFrame, n: int = 20, caption: str | None = None) -> Table | None:
    """The best configurations by the metric (ties: faster to solve, then fewer spikes), every parameter shown;
    Optuna sweeps also get the Optuna trial number, the numbering of Optuna's own figures."""
    top = best_configurations(trials[trials["metric"].notna()], n)
    if top.empty:
        return None
    if "extra" in trials:
        top["optuna_trial"] = top["trial_id"].map(dict(zip(trials["trial_id"], optuna_numbers(trials))))
    cols = [(h, c) for h, c in TOP_COLUMNS if c in top.columns and top[c].notna().any()]
    if {"alpha", "beta"} <= set(top.columns) and top["alpha"].equals(top["beta"]):  # the paper's alpha = beta grid
        cols = [("α = β", c) if c == "alpha" else (h, c) for h, c in cols if c != "beta"]
    rows = []
    for _, r in top.iterrows():
        row = []
        for _h, c in cols:
            v = r[c]
            if pd.isna(v):
                row.append(Cell("–", numeric=True))
            elif c.startswith("firing_rate"):
                row.append(Cell(f"{100 * v:.2f}", numeric=True))
            elif c == "solved":
                row.append(Cell("yes" if bool(v) else "no"))
            elif c == "optuna_trial":
                row.append(Cell(str(int(v)), numeric=True))
            elif isinstance(v, (float, np.floating)):
                row.append(Cell(f"{v:.2f}" if c == "metric" else f"{v:.3g}", numeric=True))
            else:
                row.append(Cell(str(v), numeric=isinstance(v, (int, np.integer))))
        rows.append(row)
    return Table([h for h, _ in cols], rows, caption=caption or f"Top {len(rows)} configurations by reward")


def paired_metric_figure(rows: pd.DataFrame, a_label: str, b_label: str, title: str,
                         solved_level: float | None = None) -> go.Figure | None:
    """The same grid points trained two ways, one marker per point: its metric one way (x) against the other
    (y), coloured by which side solved it. `rows`: alpha, threshold, metric_a, metric_b, solved_a, solved_b
    (snnsweep.reproduction.paired_points)."""
    if rows is None or rows.empty:
        return None
    a, b = rows["solved_a"].fillna(False).astype(bool), rows["solved_b"].fillna(False).astype(bool)
    groups = [("solved by both", a & b), (f"solved only by {a_label}", a & ~b), (f"solved only by {b_label}", ~a & b),
              ("solved by neither", ~a & ~b)]
    fig = go.Figure()
    low = float(min(rows["metric_a"].min(), rows["metric_b"].min(), 0.0))
    high = float(max(rows["metric_a"].max(), rows["metric_b"].max(), solved_level or 0.0)) + 5
    fig.add_trace(go.Scatter(x=[low, high], y=[low, high], mode="lines", line={"color": "#bbbbbb", "dash": "dot"},
                             name="equal", hoverinfo="skip"))
    for i, (name, mask) in enumerate(groups):
        part = rows[mask]
        if part.empty:
            continue
        fig.add_trace(go.Scatter(
            x=part["metric_a"], y=part["metric_b"], mode="markers", name=f"{name} ({len(part)})",
            marker={"size": 9, "color": style.colour(i)},
            customdata=np.stack([part["alpha"], part["threshold"]], axis=1),
            hovertemplate="alpha = beta %{customdata[0]}, threshold %{customdata[1]}<br>"
                          f"{a_label} %{{x:.1f}}<br>{b_label} %{{y:.1f}}<extra></extra>"))
    if solved_level is not None:
        fig.add_hline(y=solved_level, line={"color": "#999999", "width": 1})
        fig.add_vline(x=solved_level, line={"color": "#999999", "width": 1})
    fig.update_xaxes(title_text=f"best 100-episode average, {a_label}", range=[low, high])
    fig.update_yaxes(title_text=f"best 100-episode average, {b_label}", range=[low, high])
    return style.finish(fig, title, height=560, width=640)
