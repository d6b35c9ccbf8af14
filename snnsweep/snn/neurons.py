"""The LIF neuron: the spike nonlinearity with its surrogate gradient, and one membrane update.

Everything that simulates a spiking LIF layer (both timing modes, training, recording) calls
`lif_update`, so the arithmetic lives in exactly one place. The readout never spikes, so its
membrane after the last update is linear in its input currents: `readout_gains` gives the weight
of each update's current, and the network takes the readout's product once per inference.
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


def readout_gains(alpha: torch.Tensor, beta: torch.Tensor, updates: int) -> list[torch.Tensor]:
    """Weights g_1 .. g_U with mem_U = sum_u g_u * I_u for a readout that never spikes.

    With syn_u = alpha * syn_{u-1} + I_u, mem_u = beta * mem_{u-1} + syn_u (both zero at u = 0),
    I_u reaches mem_U with gain g_u = k(U - u), where k(0) = 1 and k(d) = beta * k(d-1) + alpha^d.
    alpha 0, beta 1 (the integrating readout) gives g_u = 1. Returned in update order (g_1 first).
    """
    gains = [torch.ones_like(alpha * beta)]
    alpha_pow = torch.ones_like(alpha)
    for _ in range(updates - 1):
        alpha_pow = alpha_pow * alpha
        gains.append(beta * gains[-1] + alpha_pow)
    return gains[::-1]
