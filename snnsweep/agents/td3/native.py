"""The spiking TD3 actor in native code: its forward (inference, the target actor, the actor loss's
first half) and its backward from dL/d readout (the actor loss's weight gradients).

The actor is the DQN's spiking network with an integrating readout, so it runs on the same kernel
(`snnsweep/agents/native/spiking_td.cpp`: a product with binary spikes adds the weight rows of the
neurons that fired, the LIF state stays in registers through a row's updates) through two more
entry points, `snn_forward` and `snn_backward`. The actor loss -Q1(s, tanh(mem) max_action) keeps
its critic in torch: the kernel gives mem, autograd gives dL/d mem through the critic and the tanh,
and the kernel turns that into the weight gradients. The torch path (`PopulationActor.snn`) stays
the reference and the fallback: same arithmetic, sums in another order (equal up to float rounding).
"""
from __future__ import annotations

import ctypes
import functools

import torch

from snnsweep.agents import native_update
from snnsweep.snn import SURROGATE_SCALE, SpikingNetwork

_F = ctypes.POINTER(ctypes.c_float)
_FF = ctypes.POINTER(_F)


@functools.cache
def _library() -> ctypes.CDLL:
    lib = native_update.library()
    _int, _ints = ctypes.c_int, ctypes.POINTER(ctypes.c_int)
    lib.snn_forward.restype = None
    lib.snn_forward.argtypes = [_int, _int, _int, _ints, _int, _int, _FF, _FF, _FF, _FF, _F, _F, _F, _F]
    lib.snn_backward.restype = None
    lib.snn_backward.argtypes = [_int, _int, _int, _ints, _int, _int, _FF, _FF, _FF, _FF, _F, _F, _F,
                                 ctypes.c_float, _FF]
    return lib


def _ptr(t: torch.Tensor | None) -> _F | None:
    return None if t is None else ctypes.cast(t.data_ptr(), _F)


def _rows(x: torch.Tensor, members: int, width: int) -> torch.Tensor:
    """x as float32 contiguous [members, B, width] (the kernel reads it as plain rows)."""
    if x.dim() != 3 or x.shape[0] != members or x.shape[2] != width:
        raise ValueError(f"expected [{members}, B, {width}] rows, got {list(x.shape)}")
    x = x.detach()
    return x if x.dtype == torch.float32 and x.is_contiguous() else x.to(torch.float32).contiguous()


class NativeActor:
    """The kernel bound to a spiking actor and its target: pointers into their weights (float32
    [M, in, out] per layer, stepped in place by Adam and the target update, so the pointers stay
    valid), membranes and readout gains, built once per population."""

    def __init__(self, online: SpikingNetwork, target: SpikingNetwork) -> None:
        self.lib = _library()
        tensors = dict(online.named_parameters()) | dict(online.named_buffers())
        target_tensors = dict(target.named_parameters())
        self.args = native_update.Arguments(online, tensors, tensors, target_tensors, in_place=True)
        self.weights = list(online.weights)
        self.width = list(online.sizes)

    @property
    def members(self) -> int:
        return self.args.members

    def forward(self, x: torch.Tensor, target: bool = False, spikes: bool = False
                ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Readout membranes [M, B, out] of the online (or target) actor for encoded inputs x [M, B, in],
        and with `spikes` each row's spikes per hidden layer [M, B, L] (summed over neurons and updates)."""
        a = self.args
        x = _rows(x, a.members, self.width[0])
        B = x.shape[1]
        out = torch.empty(a.members, B, self.width[-1])
        counts = torch.empty(a.members, B, a.hidden) if spikes else None
        self.lib.snn_forward(a.members, B, a.hidden, a.width, a.updates, a.chip,
                             a.target_ptrs if target else a.online_ptrs, *a.membrane_ptrs, a.gains_ptr,
                             _ptr(x), _ptr(out), _ptr(counts))
        return out, counts

    def backward(self, x: torch.Tensor, g_out: torch.Tensor) -> list[torch.Tensor]:
        """d(sum g_out * forward(x))/d weights.l [M, in, out] per layer, for the online actor."""
        a = self.args
        x = _rows(x, a.members, self.width[0])
        g = _rows(g_out, a.members, self.width[-1])
        if g.shape[1] != x.shape[1]:
            raise ValueError(f"{x.shape[1]} input rows but {g.shape[1]} gradient rows")
        grads = [torch.empty_like(w) for w in self.weights]
        ptrs = (_F * len(grads))(*[_ptr(t) for t in grads])
        self.lib.snn_backward(a.members, x.shape[1], a.hidden, a.width, a.updates, a.chip, a.online_ptrs,
                              *a.membrane_ptrs, a.gains_ptr, _ptr(x), _ptr(g), float(SURROGATE_SCALE), ptrs)
        return grads


def native_actor(actor: torch.nn.Module, target: torch.nn.Module, settings, device: torch.device) -> NativeActor | None:
    """The native backend of a population's spiking actors (`PopulationActor.snn` and its target), or None
    for the torch path: none asked for (`native_actor = false`), no spiking members, not CPU float32, or
    the kernel cannot build here (then one notice line, once per process)."""
    snn = getattr(actor, "snn", None)
    if not settings.native_actor or snn is None or not native_update.usable(snn, device):
        return None
    return NativeActor(snn, target.snn)
