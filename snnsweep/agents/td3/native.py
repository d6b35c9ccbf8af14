"""The spiking TD3 actor in native code: its forward (inference, the target actor, the actor loss's
first half) and its backward from dL/d readout (the actor loss's weight gradients).

The actor is the DQN's spiking network with an integrating readout, so it runs on the same kernel
(`snnsweep/native/spiking_td.cpp`: a product with binary spikes adds the weight rows of the
neurons that fired, the LIF state stays in registers through a row's updates) through two more
entry points, `snn_forward` and `snn_backward`. The actor loss -Q1(s, tanh(mem) max_action) keeps
its critic in torch: the kernel gives mem, autograd gives dL/d mem through the critic and the tanh,
and the kernel turns that into the weight gradients. The torch path (`PopulationActor.snn`) stays
the reference and the fallback: same arithmetic, sums in another order (equal up to float rounding).
"""
from __future__ import annotations

import torch

from snnsweep.agents import native_update
from snnsweep.native.boundary import Pointers
from snnsweep.snn import SURROGATE_SCALE, SpikingNetwork


class NativeActor:
    """The kernel bound to a spiking actor and its target: pointers into their weights (float32
    [M, in, out] per layer, stepped in place by Adam and the target update, so the pointers stay
    valid), membranes and readout gains, built once per population (`native_update.Arguments`)."""

    def __init__(self, online: SpikingNetwork, target: SpikingNetwork) -> None:
        self.lib = native_update.library()
        tensors = dict(online.named_parameters()) | dict(online.named_buffers())
        self.args = native_update.Arguments(online, tensors, tensors, dict(target.named_parameters()), in_place=True)
        self.width = self.args.width
        self._grads: Pointers | None = None

    @property
    def members(self) -> int:
        return self.args.members

    def forward(self, x: torch.Tensor, target: bool = False, spikes: bool = False
                ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Readout membranes [M, B, out] of the online (or target) actor for encoded inputs x [M, B, in],
        and with `spikes` each row's spikes per hidden layer [M, B, L] (summed over neurons and updates)."""
        a = self.args
        x = _f32(x)
        out = torch.empty(a.members, x.shape[1], self.width[-1])
        counts = torch.empty(a.members, x.shape[1], a.hidden) if spikes else None
        self.lib.snn_forward(**a.network, B=x.shape[1], weights=a.target_ptrs if target else a.online_ptrs,
                             x=x, out=out, spikes=counts)
        return out, counts

    def backward(self, x: torch.Tensor, g_out: torch.Tensor) -> list[torch.Tensor]:
        """d(sum g_out * forward(x))/d weights.l [M, in, out] per layer, for the online actor. The tensors
        returned are this actor's buffers, which the next call overwrites."""
        a = self.args
        if self._grads is None:
            self._grads = Pointers([torch.empty_like(w) for w in a.online])
        x = _f32(x)
        self.lib.snn_backward(**a.network, B=x.shape[1], weights=a.online_ptrs, x=x, g_out=_f32(g_out),
                              surrogate=float(SURROGATE_SCALE), grad=self._grads)
        return self._grads.arrays


def _f32(t: torch.Tensor) -> torch.Tensor:
    t = t.detach()
    return t if t.dtype == torch.float32 and t.is_contiguous() else t.to(torch.float32).contiguous()


def native_actor(actor: torch.nn.Module, target: torch.nn.Module, settings, device: torch.device) -> NativeActor | None:
    """The native backend of a population's spiking actors (`PopulationActor.snn` and its target), or None
    for the torch path: none asked for (`native_actor = false`), no spiking members, not CPU float32, or
    the kernel cannot build here (then one notice line, once per process)."""
    snn = getattr(actor, "snn", None)
    if not settings.native_actor or snn is None or not native_update.usable(snn, device):
        return None
    return NativeActor(snn, target.snn)
