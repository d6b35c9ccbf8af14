"""Figures and tables of the neuromorphic-emulator scores: float vs emulated return, emulated return and
retention over the grid, energy per inference, and the reward-vs-energy Pareto front.

Input: the trials that have a score, with it spread into columns (`scored_trials`); energies are the
emulator's estimates from published per-operation figures, and the titles say so. A group of models
that all get the same emulated return (the emulated policy never responds: in the chip's timing at
T = 3 no spike reaches the readout) is said in words and kept out of the retention colour scale and the
Pareto front: there retention is the float return's reciprocal times a constant, not what the chip keeps.
"""
from __future__ import annotations

import numpy as np
import pandas as pd
import plotly.graph_objects as go

from snnsweep.dashboards import grid, style
from snnsweep.dashboards.common import param_hover, pareto_figure
from snnsweep.dashboards.page import Cell, Note, Table

SCORE_COLUMNS = ("emulated_return_mean", "float_return_mean", "retention", "energy_total_nj",
                 "energy_ann_nj")
HOVER_LABELS = {"timing": "training timing"}  # the trial's timing column is the training's, not the engine's
SILENT_KEYS = ("sweep", "timing", "sim_time", "encoding")  # a group of models whose emulated returns are compared


def scored_trials(trials: pd.DataFrame) -> pd.DataFrame:
    """The trials that have an emulator score, its dict (load_trials' `emulator` column) spread into columns."""
    if "emulator" not in trials:
        return trials.iloc[0:0]
    has = trials[trials["emulator"].map(lambda e: isinstance(e, dict) and bool(e))]
    if has.empty:
        return has
    scores = pd.DataFrame.from_records(list(has["emulator"]), index=has.index)
    # a score key that is also a trial column (timing: the engine's, not the training's) gets a prefix
    scores = scores.rename(columns={c: f"score_{c}" for c in scores.columns if c in has.columns})
    out = has.join(scores)
    if "retention" not in out and "emulator_retention" in out:
        out["retention"] = out["emulator_retention"]
    for c in SCORE_COLUMNS:
        out[c] = pd.to_numeric(out[c], errors="coerce") if c in out else float("nan")
    return out


def silent_mask(joined: pd.DataFrame) -> pd.Series:
    """True for the models of a group (sweep, training timing, T, encoding) of at least two whose emulated
    returns are all the same: an emulated policy that never responds to its input."""
    keys = [k for k in SILENT_KEYS if k in joined]
    ret = joined["emulated_return_mean"]
    if not keys or ret.notna().sum() == 0:
        return pd.Series(False, index=joined.index)
    g = joined.assign(_r=ret).groupby(keys, dropna=False)["_r"]
    n, lo, hi = g.transform("count"), g.transform("min"), g.transform("max")
    return (n >= 2) & ret.notna() & ((hi - lo).abs() <= 1e-9 * np.maximum(1.0, hi.abs()))


def silent_notes(joined: pd.DataFrame) -> list[Note]:
    """One sentence per sweep, training timing and simulation time whose emulated policy never responds."""
    d = joined[silent_mask(joined)]
    if d.empty:
        return []
    keys = [k for k in ("sweep", "timing", "sim_time") if k in d]
    many_sweeps = "sweep" in joined and joined["sweep"].nunique() > 1
    notes = []
    for key, g in d.groupby(keys, dropna=False, sort=True):
        k = dict(zip(keys, key if isinstance(key, tuple) else (key,)))
        encs = ", ".join(grid.encodings_of(g))
        values = sorted({f"{v:.2f}" for v in g["emulated_return_mean"]})
        engine = _timings(g["score_timing"]) if "score_timing" in g else "unrecorded"
        where = (f"{k['sweep']}, " if many_sweeps else "") + f"T = {int(k['sim_time'])}"
        notes.append(Note(
            f"{where}: every one of the {len(g)} scored models ({encs}; trained with {k.get('timing', '?')} timing, "
            f"emulated with {engine} timing) gets the same emulated return, {' / '.join(values)}: the emulated "
            "policy never responds to its input. Its retention only restates the float return, so these models "
            "are grey in the scatter and left out of the retention colour scale and the reward-vs-energy front.",
            "warn"))
    return notes


def float_vs_emulated(joined: pd.DataFrame) -> go.Figure | None:
    d = joined[joined["float_return_mean"].notna() & joined["emulated_return_mean"].notna()]
    if d.empty:
        return None
    silent = silent_mask(d)
    fig = go.Figure()
    for part, is_silent in ((d[~silent], False), (d[silent], True)):
        if part.empty:
            continue
        ret = part["retention"].where(part["retention"].notna(),
                                      part["emulated_return_mean"] / part["float_return_mean"])
        text = [f"{h}<br>emulated with {e} timing<br>retention {r:.3f}"
                for h, e, r in zip(param_hover(part, HOVER_LABELS), _engine_timing(part), ret)]
        marker = ({"size": 9, "color": "#9aa3b5", "symbol": "x"} if is_silent else
                  {"size": 9, "color": ret, **style.RETENTION_SCALE,
                   "colorbar": {"title": {"text": "retention"}}})
        fig.add_trace(go.Scatter(
            x=part["float_return_mean"], y=part["emulated_return_mean"], mode="markers", text=text, marker=marker,
            name="emulated policy never responds (same return for every model)" if is_silent else "trials",
            hovertemplate="%{text}<br>float return %{x:.2f}<br>emulated return %{y:.2f}<extra></extra>"))
    lo = float(min(d["float_return_mean"].min(), d["emulated_return_mean"].min()))
    hi = float(max(d["float_return_mean"].max(), d["emulated_return_mean"].max()))
    fig.add_trace(go.Scatter(x=[lo, hi], y=[lo, hi], mode="lines", name="emulated = float",
                             line={"dash": "dash", "color": "#6b7280"}, hoverinfo="skip"))
    fig.update_xaxes(title_text="float (PyTorch) return, mean over episodes")
    fig.update_yaxes(title_text="emulated (fixed-point) return, mean over episodes")
    return style.finish(fig, "Emulator · float vs emulated closed-loop return",
                        legend={"orientation": "h", "x": 0, "y": 1.02, "yanchor": "bottom"})


def _engine_timing(d: pd.DataFrame) -> list[str]:
    return [str(v) if pd.notna(v) else "unrecorded" for v in d["score_timing"]] if "score_timing" in d else [
        "unrecorded"] * len(d)


def _timings(values) -> str:
    return " and ".join(sorted({str(v) for v in values if pd.notna(v)})) or "unrecorded"


def retention_heatmaps(joined: pd.DataFrame) -> list[go.Figure]:
    """Per training timing, the emulated return and the retention over the grid (the models whose policy
    responds); titles name the engine's timing, the subplots the simulation time and encoding."""
    if "retention" not in joined or joined["retention"].notna().sum() == 0:
        return []
    responds = joined[joined["retention"].notna() & ~silent_mask(joined)]
    figs = []
    for timing, g in responds.groupby("timing", dropna=False, sort=True):
        engine = _timings(g["score_timing"]) if "score_timing" in g else "unrecorded"
        times = ", ".join(str(int(t)) for t in sorted(g["sim_time"].dropna().unique()))
        suffix = (f" · trained with {timing if pd.notna(timing) else '?'} timing, emulated with {engine} timing, "
                  f"T = {times}")
        for value in ("emulated_return_mean", "retention"):
            fig = grid.metric_heatmaps(g, value, suffix)
            if fig is not None:
                figs.append(fig)
    return figs


GROUP_LABELS = {"sweep": "sweep", "env_id": "environment", "sim_time": "simulation time", "encoding": "encoding", "variant": "variant"}


def energy_figure(joined: pd.DataFrame) -> go.Figure | None:
    """Energy per inference of each scored SNN next to the MAC energy of the equivalent ANN, per group."""
    d = joined[joined["energy_total_nj"].notna()].copy()
    if d.empty:
        return None
    key = [c for c in GROUP_LABELS if c in d and d[c].nunique() > 1]
    d["group"] = [" · ".join(str(r[c]) if c != "sim_time" else f"T={int(r[c])}" for c in key) or "all"
                  for _, r in d.iterrows()]
    d = d.sort_values(key or "trial_id")
    fig = go.Figure()
    fig.add_trace(go.Box(x=d["group"], y=d["energy_total_nj"], name="SNN on emulated chip", boxpoints="all",
                         jitter=0.4, pointpos=0, text=param_hover(d, HOVER_LABELS), marker={"color": "#00a676"},
                         hovertemplate="%{text}<br>energy %{y:.3g} nJ<extra>SNN</extra>"))
    energies = list(d["energy_total_nj"])
    if "energy_ann_nj" in d and d["energy_ann_nj"].notna().any():
        a = d.groupby("group", sort=False)["energy_ann_nj"].mean().reset_index()
        energies += list(a["energy_ann_nj"])
        fig.add_trace(go.Scatter(x=a["group"], y=a["energy_ann_nj"], mode="markers",
                                 name="equivalent ANN (MACs)", marker={"symbol": "diamond", "size": 12,
                                                                       "color": "#636efa"},
                                 hovertemplate="%{x}<br>ANN energy %{y:.3g} nJ<extra>ANN</extra>"))
    fig.update_xaxes(title_text=" · ".join(GROUP_LABELS[c] for c in key) if key else "all scored trials")
    fig.update_yaxes(title_text=style.ENERGY, **style.log_ticks(energies, "nJ"))
    return style.finish(fig, "Emulator · energy per inference (estimate from published per-operation energies)")


def energy_pareto(joined: pd.DataFrame) -> go.Figure | None:
    """Reward against energy over the models whose emulated policy responds (a front over identical returns
    would be one point)."""
    return pareto_figure(joined[~silent_mask(joined)], "emulated_return_mean", "energy_total_nj",
                         x_title="emulated return (mean over episodes)", y_title=style.ENERGY, log_unit="nJ",
                         x_name="emulated return", y_name="energy (nJ)", hover_labels=HOVER_LABELS,
                         title="Emulator · reward vs energy: Pareto front (more reward, less energy)")


def emulator_table(joined: pd.DataFrame) -> Table | None:
    """Per sweep (where several), training timing, T and encoding: float and emulated return beside the
    retention, and the energies. A group whose policy never responds says so instead of a retention."""
    if joined.empty:
        return None
    keys = [k for k in ("sim_time", "encoding", "timing", "sweep") if k in joined
            and (k != "sweep" or joined["sweep"].nunique() > 1)]
    d = joined.assign(_silent=silent_mask(joined))
    rows = []
    for key, g in d.groupby(keys, dropna=False, sort=True):
        k = dict(zip(keys, key if isinstance(key, tuple) else (key,)))
        silent = bool(g["_silent"].all())
        row = [Cell(str(k[c]) if c != "sim_time" else str(int(k[c])), numeric=c == "sim_time") for c in keys]
        row.append(Cell(str(len(g)), numeric=True))
        row += [Cell(_num(g["float_return_mean"].mean(), ".2f"), numeric=True),
                Cell(_num(g["emulated_return_mean"].mean(), ".2f"), numeric=True)]
        if silent:
            why = (f"every model's emulated return is {g['emulated_return_mean'].iloc[0]:.2f}: retention = that / "
                   "the float return")
            row += [Cell("never responds", title=why), Cell("–", numeric=True)]
        else:
            row += [Cell(_num(g["retention"].mean(), ".3f"), numeric=True),
                    Cell(_num(g["retention"].min(), ".3f"), numeric=True)]
        row += [Cell(_num(g["energy_total_nj"].mean(), ".3g"), numeric=True),
                Cell(_num(g["energy_ann_nj"].mean(), ".3g"), numeric=True)]
        rows.append(row)
    names = {"sweep": "sweep", "timing": "training timing", "sim_time": "T", "encoding": "encoding"}
    return Table([names[k] for k in keys] + ["scored", "float return (mean)", "emulated return (mean)",
                                             "retention (mean)", "retention (min)", "SNN energy / inference (nJ, est.)",
                                             "ANN energy / inference (nJ, est.)"], rows,
                 caption="Neuromorphic emulator · float and emulated closed-loop return, retention (emulated / float) "
                         "and energy per inference",
                 note="Returns are means over the scored models of each row. \"never responds\": every model of the "
                      "row gets the same emulated return. Energies are estimates from published per-operation "
                      "figures, not measurements; the paper reports no emulator or energy numbers.")


def _num(v, fmt: str) -> str:
    return "–" if v is None or pd.isna(v) else format(v, fmt)


def emulator_blocks(joined: pd.DataFrame) -> list:
    """What a page shows of the emulator: the sentences, the table and the figures."""
    figs = [float_vs_emulated(joined), *retention_heatmaps(joined), energy_figure(joined), energy_pareto(joined)]
    table = emulator_table(joined)
    return [*silent_notes(joined), *([table] if table else []), *[f for f in figs if f is not None]]
