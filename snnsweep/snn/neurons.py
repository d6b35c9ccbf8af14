"""The LIF neuron: the spike nonlinearity with its surrogate gradient, and one membrane update.

Everything that simulates a LIF layer (both timing modes, training, recording) calls
`lif_update`, so the arithmetic lives in exactly one place.
"""
from __future__ import annotations

import torch

SURROGATE_SCALE = 100.0  # SuperSpike fast-sigmoid steepness used by the paper's code


class SuperSpike(torch.autograd.Function):
    """Heaviside step forward; d/dx = 1 / (scale * |x| + 1)^2 backward (Zenke & Ganguli, 2018)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        ctx.save_for_backward(x)
        return (x > 0).to(x.dtype)

    @staticmethod
    def backward(ctx, grad_output: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        (x,) = ctx.saved_tensors
        return grad_output / (SURROGATE_SCALE * x.abs() + 1.0) ** 2


spike_fn = SuperSpike.apply


def lif_update(
    syn: torch.Tensor | None,
    mem: torch.Tensor,
    current: torch.Tensor,
    alpha: torch.Tensor | float | None,
    beta: torch.Tensor | float,
    theta: torch.Tensor | float | None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """One update of a LIF population; returns (syn, mem, spikes).

    syn = alpha * syn + current   (alpha None: current injection, syn = current)
    mem = beta * mem + syn
    spikes = H(mem - theta); spiking neurons are hard-reset to 0 (theta None: readout, no spikes).

    The reset is a masked fill, as the published code's `new_mem[c] = 0`: no gradient flows
    through a neuron's membrane in the update where it was reset.
    """
    syn = current if alpha is None else alpha * syn + current
    mem = beta * mem + syn
    if theta is None:
        return syn, mem, None
    over = mem - theta
    spikes = spike_fn(over)
    mem = mem.masked_fill(over > 0, 0.0)
    return syn, mem, spikes
