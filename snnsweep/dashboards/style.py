"""Shared look of every dashboard figure: axis labels (with units), colours, layout defaults."""
from __future__ import annotations

import math
from collections.abc import Iterable

import plotly.graph_objects as go

# Axis labels, one place. Decays are factors per simulation step; thresholds and membrane
# potentials are in the network's arbitrary units (a.u.) because weights are unitless.
DECAY = "decay α = β (per sim. step)"
THRESHOLD = "threshold θ (a.u.)"
SIM_TIME = "simulation time T (steps per observation)"
METRIC = "reward: max 100-episode average (return)"
EVAL_RETURN = "evaluation return (mean over episodes)"
TRAIN_RETURN = "training return (per episode)"
ENV_STEPS = "environment steps"
EPISODE = "training episode"
EPISODES_TO_SOLVE = "episodes to solve (episodes)"
FIRING_RATE = "firing rate (% of neuron-steps)"
ENERGY = "energy per inference (nJ, estimate)"
RETENTION = "retention (emulated / float return)"

VARIANT_COLOURS = {"ann": "#636efa", "snn-uniform": "#ef553b", "snn-random": "#00a676"}
PALETTE = ["#636efa", "#ef553b", "#00a676", "#ab63fa", "#ffa15a", "#19d3f3", "#ff6692", "#b6e880"]
COLOURSCALE = "Viridis"
# one colour per input encoding wherever an encoding is a line or a bar (Table 1's chart, Fig. 4)
ENCODING_COLOURS = {"one-neuron": PALETTE[0], "two-neuron": PALETTE[1]}
# retention means the same colour on every page: red below 1 (the chip loses reward), yellow at 1, green
# above, on a fixed 0..2 range so that 1 is the middle
RETENTION_SCALE = {"colorscale": "RdYlGn", "cmin": 0.0, "cmax": 2.0}
SUBPLOT_TITLE_PX = 13


def encoding_colour(encoding: str, i: int) -> str:
    return ENCODING_COLOURS.get(encoding, PALETTE[(i + len(ENCODING_COLOURS)) % len(PALETTE)])


def log_ticks(values: Iterable[float], unit: str) -> dict:
    """Axis settings of a log axis whose every tick is a whole number with its unit (1, 2, 5 per decade):
    plotly's own log ticks over less than a decade label only the mantissas ("2 3 4 5"), so 20.6 nJ read "2"."""
    v = [float(x) for x in values if x is not None and x > 0 and math.isfinite(x)]
    if not v:
        return {"type": "log"}
    lo, hi = math.floor(math.log10(min(v))), math.ceil(math.log10(max(v)))
    ticks = [m * 10.0 ** d for d in range(lo, hi + 1) for m in (1, 2, 5)]
    ticks = [t for t in ticks if min(v) / 2.5 <= t <= max(v) * 2.5]
    return {"type": "log", "tickmode": "array", "tickvals": ticks, "ticktext": [f"{t:g} {unit}" for t in ticks],
            "minor": {"showgrid": False}}


def colour(i: int) -> str:
    return PALETTE[i % len(PALETTE)]


def finish(fig: go.Figure, title: str, height: int = 450, **layout) -> go.Figure:
    """Title, template and margins shared by all figures."""
    layout = {"margin": {"l": 60, "r": 30, "t": 70, "b": 55}, "hoverlabel": {"align": "left"}, **layout}
    fig.update_layout(title={"text": title, "x": 0.01, "xanchor": "left"}, template="plotly_white", height=height,
                      **layout)
    return fig

