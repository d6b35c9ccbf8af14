"""Shared look of every dashboard figure: axis labels (with units), colours, layout defaults."""
from __future__ import annotations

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


def colour(i: int) -> str:
    return PALETTE[i % len(PALETTE)]


def finish(fig: go.Figure, title: str, height: int = 450, **layout) -> go.Figure:
    """Title, template and margins shared by all figures."""
    layout = {"margin": {"l": 60, "r": 30, "t": 70, "b": 55}, "hoverlabel": {"align": "left"}, **layout}
    fig.update_layout(title={"text": title, "x": 0.01, "xanchor": "left"}, template="plotly_white", height=height,
                      **layout)
    return fig

