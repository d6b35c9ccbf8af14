"""Figures and tables of a TD3 study (the paper's Section 4): ANN vs SNN-uniform vs SNN-random.

Fig. 5: learning curves per variant, mean with the 2nd-97th percentile band across seeds.
Table 3: paired t-test of the SNN-uniform vs SNN-random training rewards. Table 4: firing
rates per env and hidden layer. Fig. 6: spike raster of one evaluation episode. Pure functions
of the trials frame (and, for the raster, of the arrays read from a trial's raster.npz).
"""
from __future__ import annotations

import base64
import struct
import zlib
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pandas as pd
import plotly.graph_objects as go
from plotly.subplots import make_subplots

from snnsweep.agents import raster
from snnsweep.dashboards import stats, style
from snnsweep.dashboards.page import Cell, Table

VARIANTS = ("ann", "snn-uniform", "snn-random")


def variants_of(trials: pd.DataFrame) -> list[str]:
    present = list(dict.fromkeys(trials["variant"].dropna()))
    return [v for v in VARIANTS if v in present] + sorted(v for v in present if v not in VARIANTS)


def _hex_rgba(hex_colour: str, alpha: float) -> str:
    h = hex_colour.lstrip("#")
    return f"rgba({int(h[0:2], 16)},{int(h[2:4], 16)},{int(h[4:6], 16)},{alpha})"


MARKERS_BELOW = 30  # a curve of fewer points gets markers: a one-point line would not show at all


def _band_traces(fig: go.Figure, band: pd.DataFrame, name: str, colour: str, xlabel: str, *, row: int | None = None,
                 col: int | None = None, showlegend: bool = True) -> None:
    """Percentile band (filled between lo and hi) and the mean line of one variant."""
    lo, hi = stats.BAND_PERCENTILES
    at = {"row": row, "col": col} if row is not None else {}
    fig.add_trace(go.Scatter(x=band["x"], y=band["hi"], mode="lines", line={"width": 0}, showlegend=False,
                             legendgroup=name, hoverinfo="skip", name=f"{name} p{hi:g}"), **at)
    fig.add_trace(go.Scatter(x=band["x"], y=band["lo"], mode="lines", line={"width": 0}, fill="tonexty",
                             fillcolor=_hex_rgba(colour, 0.2), showlegend=False, legendgroup=name,
                             hoverinfo="skip", name=f"{name} p{lo:g}"), **at)
    fig.add_trace(go.Scatter(
        x=band["x"], y=band["mean"], mode="lines+markers" if len(band) < MARKERS_BELOW else "lines", name=name,
        legendgroup=name, showlegend=showlegend, line={"color": colour, "width": 2}, marker={"size": 7},
        customdata=np.stack([band["lo"], band["hi"], band["n"]], axis=1),
        hovertemplate=f"{name}<br>{xlabel} %{{x:,.0f}}<br>mean %{{y:.1f}}<br>p{lo:g}–p{hi:g}: "
                      "%{customdata[0]:.1f} … %{customdata[1]:.1f}<br>seeds: %{customdata[2]}<extra></extra>",
    ), **at)


def _add_variant_bands(fig: go.Figure, trials: pd.DataFrame, curves_of, x_hover: str, legend: set[str] | None = None,
                       **at) -> bool:
    """Mean line and percentile band per variant; `curves_of(rows)` gives that variant's (x, y) per seed.
    `legend` collects the variants already in the legend (a panel figure lists each once). True if any drawn."""
    drawn = False
    for v in variants_of(trials):
        band = stats.percentile_band(c for c in curves_of(trials[trials["variant"] == v]) if len(c[0]))
        if band.empty:
            continue
        show = legend is None or v not in legend
        _band_traces(fig, band, v, style.VARIANT_COLOURS.get(v, style.colour(len(fig.data))), x_hover,
                     showlegend=show, **at)
        if legend is not None:
            legend.add(v)
        drawn = True
    return drawn


def _band_title(title: str) -> str:
    lo, hi = stats.BAND_PERCENTILES
    return f"{title}, mean and p{lo:g}–p{hi:g} band across seeds"


def _variant_bands(trials: pd.DataFrame, curves_of, x_hover: str, x_title: str, y_title: str,
                   title: str) -> go.Figure | None:
    fig = go.Figure()
    if not _add_variant_bands(fig, trials, curves_of, x_hover):
        return None
    fig.update_xaxes(title_text=x_title)
    fig.update_yaxes(title_text=y_title)
    return style.finish(fig, _band_title(title), legend={"title": {"text": "variant"}})


def _eval_curves(rows: pd.DataFrame):
    return [stats.eval_curve(e) for e in rows["extra"]]


def _training_curves(rows: pd.DataFrame):
    return [(np.arange(1, len(r) + 1), r) for r in rows["returns"] if r is not None]


def _curve_rows(trials: pd.DataFrame, env_id: str) -> pd.DataFrame:
    return trials[(trials["env_id"] == env_id) & trials["status"].isin(("completed", "running", "failed"))]


def learning_curves(trials: pd.DataFrame, env_id: str) -> go.Figure | None:
    """Fig. 5: evaluation return vs environment steps per variant, mean and 2nd-97th percentile band over seeds."""
    return _variant_bands(_curve_rows(trials, env_id), _eval_curves, "step", style.ENV_STEPS, style.EVAL_RETURN,
                          f"Fig. 5 · {env_id}: evaluation return")


def training_curves(trials: pd.DataFrame, env_id: str) -> go.Figure | None:
    """Training return per episode (the data of the t-test), mean and percentile band over seeds."""
    return _variant_bands(trials[trials["env_id"] == env_id], _training_curves, "episode", style.EPISODE,
                          style.TRAIN_RETURN, f"{env_id}: training return per episode")


def has_eval_curve(trials: pd.DataFrame) -> bool:
    return any(len(stats.eval_curve(e)[0]) for e in trials["extra"])


def learning_curve_panels(trials: pd.DataFrame, envs: Sequence[str] | None = None,
                          title: str = "Fig. 5 · learning curves per environment") -> go.Figure | None:
    """Fig. 5 as the paper lays it out: one panel per environment, every variant's band in each.

    A panel plots the evaluation return against environment steps where its environment's trials
    recorded an evaluation curve, else the training return per episode (its axes say which).
    """
    envs = list(envs) if envs is not None else sorted(trials["env_id"].dropna().unique())
    envs = [e for e in envs if (trials["env_id"] == e).any()]
    if not envs:
        return None
    cols = 2 if len(envs) > 1 else 1
    nrows = (len(envs) + cols - 1) // cols
    fig = make_subplots(rows=nrows, cols=cols, subplot_titles=envs, horizontal_spacing=0.09,
                        vertical_spacing=0.16 if nrows > 1 else 0.1)
    legend: set[str] = set()
    drawn = False
    for k, env in enumerate(envs):
        r, c = k // cols + 1, k % cols + 1
        rows = _curve_rows(trials, env)
        if has_eval_curve(rows):
            ok = _add_variant_bands(fig, rows, _eval_curves, "step", legend, row=r, col=c)
            x_title, y_title = style.ENV_STEPS, style.EVAL_RETURN
        else:
            ok = _add_variant_bands(fig, rows, _training_curves, "episode", legend, row=r, col=c)
            x_title, y_title = style.EPISODE + " (no evaluation curve)", style.TRAIN_RETURN
        fig.update_xaxes(title_text=x_title, row=r, col=c)
        fig.update_yaxes(title_text=y_title, row=r, col=c)
        drawn = drawn or ok
    if not drawn:
        return None
    fig.update_annotations(font_size=13)
    return style.finish(fig, _band_title(title), height=140 + 330 * nrows, legend={"title": {"text": "variant"}})


def _p_text(p: float) -> str:
    return "p < 0.001" if p < 0.001 else f"p = {p:.3f}"


def ttest_cell(r: stats.PairedTest) -> Cell:
    """The paper's way of writing the test (t = …, p < 0.001), or n/a with the reason."""
    if r.reason:
        return Cell("n/a", title=r.reason)
    return Cell(f"t = {r.t:.2f}, {_p_text(r.p)}", title=f"p = {r.p:.3g}")


def ttest_table(trials: pd.DataFrame, a: str = "snn-uniform", b: str = "snn-random") -> Table | None:
    """Table 3: the paired t-test per environment, formatted like the paper (t = …, p < 0.001)."""
    tests = stats.paired_training_ttest(trials, a, b)
    if not tests:
        return None

    def num(v: float, fmt: str) -> Cell:
        return Cell("–" if np.isnan(v) else format(v, fmt), numeric=True)

    rows = [[Cell(r.env_id), ttest_cell(r), num(r.t, ".3f"), num(r.p, ".3g"), Cell(str(r.n_pairs), numeric=True),
             Cell(f"{r.n_seeds_a} / {r.n_seeds_b}", numeric=True), num(r.mean_a, ".2f"), num(r.mean_b, ".2f"),
             Cell(r.reason)] for r in tests]
    note = ("scipy.stats.ttest_rel. A pair is one training episode index k: the mean over a variant's seeds of "
            "the k-th episode's return, for k up to the shortest seed's episode count (budgets are in steps, so "
            "seeds differ in episodes). t < 0: the first variant earned less.")
    columns = ["environment", "significance", "t", "p", "pairs (episodes)", f"seeds {a} / {b}",
               f"mean train return {a}", f"mean train return {b}", "why no test"]
    if not any(r.reason for r in tests):
        columns, rows = columns[:-1], [row[:-1] for row in rows]
    return Table(columns, rows, caption=f"Table 3 · dependent t-test for paired samples: {a} vs {b} training rewards",
                 note=note)


def firing_table(trials: pd.DataFrame) -> Table | None:
    """Table 4: average firing rates in hidden layers one and two per env (and variant), in %."""
    f = stats.firing_rate_table(trials)
    if f.empty:
        return None

    def pct(m, s):
        if pd.isna(m):
            return Cell("–", numeric=True)
        return Cell(f"{100 * m:.2f}%", numeric=True, title=None if pd.isna(s) else f"std across seeds {100 * s:.2f}%")

    rows = [[Cell(r.env_id), Cell(r.variant), Cell(str(int(r.n)), numeric=True), pct(r.l1_mean, r.l1_std),
             pct(r.l2_mean, r.l2_std)] for r in f.itertuples()]
    return Table(["environment", "variant", "seeds", "hidden layer 1", "hidden layer 2"], rows,
                 caption="Table 4 · average firing rates in the hidden layers (mean over seeds)",
                 note="Fraction of neuron-updates with a spike, measured by the trainer over its evaluation "
                      "episodes; hover for the std across seeds.")


# --- Fig. 6: spike raster -----------------------------------------------------------------------

def png_gray(img: np.ndarray) -> bytes:
    """Encode a 2-D uint8 array as an 8-bit grayscale PNG (no imaging library needed)."""
    img = np.ascontiguousarray(img, dtype=np.uint8)
    h, w = img.shape
    raw = np.concatenate([np.zeros((h, 1), np.uint8), img], axis=1).tobytes()  # filter byte 0 per row

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))


def raster_figure(layers: Sequence[np.ndarray], title: str, steps_per_obs: int | None = None) -> go.Figure | None:
    """Fig. 6: spikes of each hidden layer over one episode; x: simulation steps, y: neuron.

    `layers[l]` is a boolean array [steps, neurons]. Each layer is drawn as an image (a spike is a
    dark pixel) so an episode of thousands of steps by hundreds of neurons stays small and fast.
    """
    layers = [np.asarray(a, bool) for a in layers if a is not None and np.asarray(a).size]
    if not layers:
        return None
    rates = [float(a.mean()) for a in layers]
    fig = make_subplots(rows=len(layers), cols=1, shared_xaxes=True, vertical_spacing=0.1,
                        subplot_titles=[f"hidden layer {i + 1}: {a.shape[1]} neurons, firing rate {100 * r:.2f}%"
                                        for i, (a, r) in enumerate(zip(layers, rates))])
    for i, a in enumerate(layers):
        img = np.where(a.T, 0, 255).astype(np.uint8)  # rows: neurons, columns: steps
        src = "data:image/png;base64," + base64.b64encode(png_gray(img)).decode("ascii")
        fig.add_trace(go.Image(source=src, x0=0, dx=1, y0=0, dy=1, name=f"hidden layer {i + 1}",
                               hovertemplate="simulation step %{x}<br>neuron %{y}<extra></extra>"),
                      row=i + 1, col=1)
        # an image pins y to x (square pixels); a raster is thousands of steps by hundreds of neurons
        fig.update_yaxes(title_text=f"neuron (layer {i + 1})", scaleanchor=False, row=i + 1, col=1)
    x_title = "simulation step" + (f" (environment steps × T = {steps_per_obs})" if steps_per_obs else "")
    fig.update_xaxes(title_text=x_title, row=len(layers), col=1)
    return style.finish(fig, title, height=280 + 260 * len(layers))


def load_raster(source: Path | bytes) -> tuple[list[np.ndarray], int | None]:
    """A TD3 trial's raster.npz (snnsweep.agents.raster; its path or its bytes) as Fig. 6 draws it, and T.

    Per hidden layer bool [env steps * T, N], the all-zero step 0 of every inference put back,
    so the raster's mean equals the reported firing rate (`raster.per_simulation_step`).
    """
    layers, sim_time = raster.decode(source)
    return raster.per_simulation_step(layers, sim_time), sim_time


def best_raster_figure(trials: pd.DataFrame, env: str, variant: str,
                       raster_of: Callable[[pd.Series], Path | bytes | None]) -> go.Figure | None:
    """Fig. 6 for the best completed trial of `variant` on `env` that has a raster (`raster_of(row)`: its
    raster.npz file or bytes, None where it has none); None where no trial has one."""
    cand = trials[(trials["env_id"] == env) & (trials["variant"] == variant) & (trials["status"] == "completed")]
    for _, row in cand.sort_values("metric", ascending=False).iterrows():
        source = raster_of(row)
        if source is None or (isinstance(source, Path) and not source.exists()):
            continue
        layers, sim_time = load_raster(source)
        return raster_figure(
            layers, f"Fig. 6 · {env}, {variant} (trial {row['trial_id']}, seed {row['seed']}): spikes in one "
                    "evaluation episode", sim_time)
    return None
