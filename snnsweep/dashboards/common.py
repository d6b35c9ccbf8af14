"""Figures every kind of sweep uses: per-trial hover text and the Pareto-front scatter."""
from __future__ import annotations

import numpy as np
import pandas as pd
import plotly.graph_objects as go

from snnsweep.dashboards import stats, style

PARAM_FIELDS = [("trial", "trial_id", "{}"), ("env", "env_id", "{}"), ("variant", "variant", "{}"),
                ("T", "sim_time", "{:g}"), ("encoding", "encoding", "{}"), ("α", "alpha", "{:g}"),
                ("β", "beta", "{:g}"), ("θ", "threshold", "{:g}"), ("σ", "sigma", "{:g}"),
                ("timing", "timing", "{}"), ("seed", "seed", "{}")]


def param_hover(df: pd.DataFrame, labels: dict[str, str] | None = None) -> list[str]:
    """One hover text per row naming the trial's parameters (`labels`: another name for a column's label,
    e.g. the emulator's "training timing")."""
    labels = labels or {}
    fields = [(labels.get(col, label), df[col].tolist(), fmt) for label, col, fmt in PARAM_FIELDS if col in df]
    out = []
    for i in range(len(df)):
        parts = [f"{label} = {fmt.format(vals[i])}" for label, vals, fmt in fields if not pd.isna(vals[i])]
        out.append("<br>".join(parts))
    return out


def pareto_figure(df: pd.DataFrame, maximise: str, minimise: str, *, x_title: str, y_title: str, title: str,
                  x_name: str, y_name: str, y_scale: float = 1.0, log_unit: str | None = None,
                  hover_labels: dict[str, str] | None = None) -> go.Figure | None:
    """Every trial as a point (x: `maximise`, y: `minimise`), the non-dominated ones joined as the front.
    `x_name` / `y_name` (with their unit) name the values in the hover; `log_unit`: a log y axis whose ticks
    carry that unit."""
    d = df[df[maximise].notna() & df[minimise].notna()].copy()
    if d.empty:
        return None
    d["_y"] = d[minimise].astype(float) * y_scale
    front = stats.pareto_mask(d[maximise], d["_y"])
    hover = np.array(param_hover(d, hover_labels), dtype=object)
    values = f"<br>{x_name} %{{x:.4g}}<br>{y_name} %{{y:.4g}}"
    fig = go.Figure()
    fig.add_trace(go.Scatter(x=d.loc[~front, maximise], y=d.loc[~front, "_y"], mode="markers", name="dominated",
                             marker={"color": "#9aa3b5", "size": 7}, text=hover[~front],
                             hovertemplate="%{text}" + values + "<extra>dominated</extra>"))
    f = d[front].sort_values(maximise)
    fig.add_trace(go.Scatter(x=f[maximise], y=f["_y"], mode="lines+markers", name="Pareto front",
                             marker={"color": "#ef553b", "size": 10}, line={"dash": "dot"},
                             text=np.array(param_hover(f, hover_labels), dtype=object),
                             hovertemplate="%{text}" + values + "<extra>Pareto front</extra>"))
    fig.update_xaxes(title_text=x_title)
    fig.update_yaxes(title_text=y_title, **(style.log_ticks(d["_y"], log_unit) if log_unit else {}))
    return style.finish(fig, title)
