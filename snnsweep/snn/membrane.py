"""Membrane parameters of a population: uniform, or randomised per neuron (the paper's Section 2.3)."""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from snnsweep.params import PARAMETERS

MEMBRANE_FIELDS = ("alpha", "beta", "threshold", "sigma")  # each a row of snnsweep.params.PARAMETERS


@dataclass(frozen=True)
class Membrane:
    """One member's membrane parameters (means, when sigma > 0)."""

    alpha: float  # synaptic current decay
    beta: float  # membrane voltage decay
    threshold: float  # firing threshold
    sigma: float = 0.0  # relative std of the per-neuron draw; the paper's randomised runs use 0.1

    def __post_init__(self) -> None:
        """Each field against its range in snnsweep.params.PARAMETERS (ValueError: `beta must lie in [0, 1], got 1.2`)."""
        for name in MEMBRANE_FIELDS:
            PARAMETERS[name].require(getattr(self, name))


def draw_layer(
    membrane: Membrane, width: int, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """alpha, beta, theta of one hidden layer of one member, each [width].

    Per neuron x ~ N(mu, (sigma mu)^2), drawn once and fixed, and clipped to the parameter's range
    (alpha, beta to [0, 1], theta to >= 0). With sigma = 0 every neuron gets the mean (no random
    numbers are consumed).
    """
    values = []
    for name in ("alpha", "beta", "threshold"):
        mu, bound = getattr(membrane, name), PARAMETERS[name].bound
        v = torch.full((width,), float(mu))
        if membrane.sigma > 0:
            v = v + torch.randn(width, generator=generator) * (membrane.sigma * mu)
        values.append(v.clamp(min=bound.low, max=bound.high))
    return values[0], values[1], values[2]


def stack_layers(
    membranes: Sequence[Membrane], widths: Sequence[int], generators: Sequence[torch.Generator]
) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    """Per hidden layer, (alpha, beta, theta) stacked over members as [P, 1, width]."""
    per_member = [
        [draw_layer(m, w, g) for w in widths] for m, g in zip(membranes, generators, strict=True)
    ]
    layers = []
    for li in range(len(widths)):
        layers.append(
            tuple(torch.stack([pm[li][k] for pm in per_member]).unsqueeze(1) for k in range(3))
        )
    return layers  # type: ignore[return-value]
