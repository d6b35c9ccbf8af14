"""Figures of the neuromorphic-emulator scores: float vs emulated return, retention over the grid,
energy per inference, and the reward-vs-energy Pareto front.

Input: the trials that have a score, with it spread into columns (`scored_trials`); energies are the
emulator's estimates from published per-operation figures, and the titles say so.
"""
from __future__ import annotations

import pandas as pd
import plotly.graph_objects as go

from snnsweep.dashboards import grid, style
from snnsweep.dashboards.common import param_hover, pareto_figure

SCORE_COLUMNS = ("emulated_return_mean", "float_return_mean", "retention", "energy_total_nj",
                 "energy_ann_nj")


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


def float_vs_emulated(joined: pd.DataFrame) -> go.Figure | None:
    d = joined[joined["float_return_mean"].notna() & joined["emulated_return_mean"].notna()]
    if d.empty:
        return None
    ret = d["retention"] if "retention" in d else d["emulated_return_mean"] / d["float_return_mean"]
    text = [f"{h}<br>retention {r:.3f}" for h, r in zip(param_hover(d), ret)]
    fig = go.Figure(go.Scatter(
        x=d["float_return_mean"], y=d["emulated_return_mean"], mode="markers", name="trials", text=text,
        marker={"size": 9, "color": ret, "colorscale": "RdYlGn", "cmin": 0, "cmax": 1.1,
                "colorbar": {"title": {"text": "retention"}}},
        hovertemplate="%{text}<br>float return %{x:.2f}<br>emulated return %{y:.2f}<extra></extra>"))
    lo = float(min(d["float_return_mean"].min(), d["emulated_return_mean"].min()))
    hi = float(max(d["float_return_mean"].max(), d["emulated_return_mean"].max()))
    fig.add_trace(go.Scatter(x=[lo, hi], y=[lo, hi], mode="lines", name="emulated = float",
                             line={"dash": "dash", "color": "#6b7280"}, hoverinfo="skip"))
    fig.update_xaxes(title_text="float (PyTorch) return, mean over episodes")
    fig.update_yaxes(title_text="emulated (fixed-point) return, mean over episodes")
    return style.finish(fig, "Emulator · float vs emulated closed-loop return",
                        legend={"orientation": "h", "x": 0, "y": 1.02, "yanchor": "bottom"})


def _timings(values) -> str:
    return " and ".join(sorted({str(v) for v in values if pd.notna(v)})) or "unrecorded"


def retention_heatmaps(joined: pd.DataFrame) -> list[go.Figure]:
    """Retention over the grid, one figure per training timing; titles name the engine's timing, the
    subplots the simulation time and encoding."""
    if "retention" not in joined or joined["retention"].notna().sum() == 0:
        return []
    figs = []
    for timing, g in joined[joined["retention"].notna()].groupby("timing", dropna=False, sort=True):
        engine = _timings(g["score_timing"]) if "score_timing" in g else "unrecorded"
        times = ", ".join(str(int(t)) for t in sorted(g["sim_time"].dropna().unique()))
        fig = grid.metric_heatmaps(g, "retention", f" · trained with {timing if pd.notna(timing) else '?'} timing, "
                                                  f"emulated with {engine} timing, T = {times}")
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
                         jitter=0.4, pointpos=0, text=param_hover(d), marker={"color": "#00a676"},
                         hovertemplate="%{text}<br>energy %{y:.3g} nJ<extra>SNN</extra>"))
    if "energy_ann_nj" in d and d["energy_ann_nj"].notna().any():
        a = d.groupby("group", sort=False)["energy_ann_nj"].mean().reset_index()
        fig.add_trace(go.Scatter(x=a["group"], y=a["energy_ann_nj"], mode="markers",
                                 name="equivalent ANN (MACs)", marker={"symbol": "diamond", "size": 12,
                                                                       "color": "#636efa"},
                                 hovertemplate="%{x}<br>ANN energy %{y:.3g} nJ<extra>ANN</extra>"))
    fig.update_xaxes(title_text=" · ".join(GROUP_LABELS[c] for c in key) if key else "all scored trials")
    fig.update_yaxes(title_text=style.ENERGY, type="log")
    return style.finish(fig, "Emulator · energy per inference (estimate from published per-operation energies)")


def energy_pareto(joined: pd.DataFrame) -> go.Figure | None:
    return pareto_figure(joined, "emulated_return_mean", "energy_total_nj",
                         x_title="emulated return (mean over episodes)", y_title=style.ENERGY, log_y=True,
                         title="Emulator · reward vs energy: Pareto front (more reward, less energy)")


def emulator_figures(joined: pd.DataFrame) -> list:
    figs = [float_vs_emulated(joined), *retention_heatmaps(joined), energy_figure(joined), energy_pareto(joined)]
    return [f for f in figs if f is not None]

