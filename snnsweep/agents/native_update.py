"""The spiking DQN in native code: the update (TD losses and weight gradients) and action selection.

`td_losses` + autograd (the torch path) moves the LIF state of a whole chunk of members through
memory at every update and multiplies binary spikes as dense matrices. The native kernel
(`snnsweep/native/spiking_td.cpp`) takes a member's batch rows in blocks, each phase (target forward,
online forward, backward) over the block with one weight matrix at a time, and a product with
spikes adds the weight rows of the neurons that fired. Action selection runs the same forward, one
observation per member, with no graph to compile. Same arithmetic (the kernel's sums run in a fixed
order, so results equal the torch path's up to float rounding), for CPU float32 spiking networks;
every other case keeps the torch path.

The shared library is built on first use with the system C++ compiler (a few seconds), cached in
a folder no one else can write and verified by its hash before every load (`snnsweep.native.build`),
and called through the checked declarations of `snnsweep.native.boundary`.
"""
from __future__ import annotations

import functools

import torch

from snnsweep.native import boundary, build
from snnsweep.native.boundary import Pointers
from snnsweep.native.build import NativeUnavailable, built_now  # noqa: F401  (this module's API)
from snnsweep.snn import SURROGATE_SCALE, SpikingNetwork, encode
from snnsweep.snn.neurons import readout_gains


@functools.cache
def library() -> boundary.Library:
    """The built library with every declared entry point (built once per source, flags and CPU;
    raises NativeUnavailable)."""
    return boundary.Library(build.load())


@functools.cache
def unavailable_reason() -> str | None:
    """Why the kernel cannot run here, or None; asked once per process, so a compiler that fails
    is not run again for every population."""
    try:
        library()
    except (NativeUnavailable, OSError) as exc:
        return str(exc)
    return None


def applies(net: torch.nn.Module, device: torch.device | str) -> bool:
    """Whether the native update computes this population's update: CPU float32 spiking networks."""
    return isinstance(net, SpikingNetwork) and net.matmul_dtype is None and torch.device(device).type == "cpu"


def usable(net: torch.nn.Module, device: torch.device | str) -> bool:
    """`applies` and the kernel builds here; where it applies but cannot build, one notice line
    (once per process) and False: the population trains on the torch path."""
    if not applies(net, device):
        return False
    reason = unavailable_reason()
    if reason is not None:
        _notice_once(reason)
        return False
    return True


@functools.cache
def _notice_once(reason: str) -> None:
    from snnsweep.agents.compiling import notice

    notice(f"the native update cannot run here ({reason}); training on the torch path")


def _f32(t: torch.Tensor) -> torch.Tensor:
    return t.detach().to(torch.float32).contiguous()


class Arguments:
    """The kernels' arguments that stay fixed while a population trains: the online and target
    weights (float32 [M, in, out] per layer), the membranes (alpha, beta, theta per hidden layer
    [M, width]), the readout gains [M, T - 1] and the widths, as the keyword arguments of
    `snnsweep.native.boundary`'s declarations.

    The weights are passed as `Pointers`, built once: Adam and target copies update them in place,
    so a working set builds this once and again only when its rows change (`WorkingSet.keep`);
    every call still checks them. With `in_place`, weights that are not float32 and contiguous are
    refused (a float32 copy taken here would not see later updates); without it (arguments for one
    call) they are converted.
    """

    def __init__(self, net: SpikingNetwork, online: dict[str, torch.Tensor], buffers: dict[str, torch.Tensor],
                 target: dict[str, torch.Tensor] | None = None, in_place: bool = False) -> None:
        layers = len(net.sizes) - 1
        weights = _in_place if in_place else _f32
        self.online = [weights(online[f"weights.{i}"]) for i in range(layers)]
        self.target = None if target is None else [weights(target[f"weights.{i}"]) for i in range(layers)]
        self.members = self.online[0].shape[0]
        self.hidden = layers - 1
        self.membranes = [[_f32(buffers[f"{k}_{li}"].reshape(self.members, -1)) for li in range(self.hidden)]
                          for k in ("alpha", "beta", "theta")]
        gains = torch.stack(readout_gains(buffers["readout_alpha"], buffers["readout_beta"], net.sim_time - 1), dim=1)
        self.gains = _f32(gains.reshape(self.members, net.sim_time - 1))
        self.width = tuple(int(w) for w in net.sizes)
        self.updates, self.chip = net.sim_time - 1, int(net.timing == "chip")
        alpha, beta, theta = (Pointers(m) for m in self.membranes)
        # what every kernel of the network takes (snnsweep.native.boundary's _NETWORK and _MEMBRANES)
        self.network = dict(P=self.members, hidden=self.hidden, width=self.width, updates=self.updates,
                            chip=self.chip, alpha=alpha, beta=beta, theta=theta, gains=self.gains)
        self.online_ptrs = Pointers(self.online)
        self.target_ptrs = None if self.target is None else Pointers(self.target)
        # the kernels' outputs, allocated on first use and overwritten by every call: a working set
        # calls them at every step, where allocating costs more than the kernel
        self._greedy_out: tuple[torch.Tensor, torch.Tensor] | None = None
        self._update_out: tuple[torch.Tensor, Pointers, torch.Tensor] | None = None

    def greedy_outputs(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(actions [M] int64, spikes [M, L])."""
        if self._greedy_out is None:
            self._greedy_out = torch.empty(self.members, dtype=torch.int64), torch.empty(self.members, self.hidden)
        return self._greedy_out

    def update_outputs(self) -> tuple[torch.Tensor, Pointers, torch.Tensor]:
        """(losses [M], weight gradients like the online weights, member weights [M] of ones)."""
        if self._update_out is None:
            grads = Pointers([torch.empty_like(w) for w in self.online])
            self._update_out = torch.empty(self.members), grads, torch.ones(self.members)
        return self._update_out


def _in_place(t: torch.Tensor) -> torch.Tensor:
    t = t.detach()
    if t.dtype != torch.float32 or not t.is_contiguous():
        raise ValueError("the native kernels read weights in place: they must be float32 and contiguous")
    return t


def greedy_actions(net: SpikingNetwork, tensors: dict[str, torch.Tensor], x: torch.Tensor,
                   args: Arguments | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """argmax_a Q [M] for one encoded observation per member [M, 1, obs'], and the hidden spikes per
    member and layer [M, L], as `snnsweep.agents.dqn.greedy_actions` computes them. `args`: this
    population's `Arguments` (built from `tensors` when not given); the tensors returned are then its
    buffers, which the next call overwrites."""
    a = args or Arguments(net, tensors, tensors)
    obs = x.reshape(a.members, -1)
    if obs.dtype != torch.float32 or not obs.is_contiguous():
        obs = _f32(obs)
    actions, spikes = a.greedy_outputs()
    library().snn_greedy(**a.network, weights=a.online_ptrs, x=obs, action=actions, spikes=spikes)
    return actions, spikes


def td_update_arguments(net: SpikingNetwork, online: dict[str, torch.Tensor], target: dict[str, torch.Tensor],
                        buffers: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], gamma: float,
                        encoding: str, args: Arguments | None = None) -> dict[str, object]:
    """The keyword arguments of `snn_td_update` for this batch (the outputs `losses` and `grad` among
    them: `args`' buffers, which every call overwrites)."""
    a = args or Arguments(net, online, buffers, target)
    losses, grads, weight = a.update_outputs()
    return dict(**a.network, B=batch["reward"].shape[1], online=a.online_ptrs, target=a.target_ptrs,
                x=_f32(encode(batch["obs"], encoding)), x_next=_f32(encode(batch["next_obs"], encoding)),
                action=batch["action"].detach().to(torch.int64).contiguous(),
                reward=_f32(batch["reward"]), terminated=_f32(batch["terminated"]), weight=weight,
                gamma=float(gamma), surrogate=float(SURROGATE_SCALE), losses=losses, grad=grads)


def td_update(
    net: SpikingNetwork,
    online: dict[str, torch.Tensor],
    target: dict[str, torch.Tensor],
    buffers: dict[str, torch.Tensor],
    batch: dict[str, torch.Tensor],
    gamma: float,
    encoding: str,
    args: Arguments | None = None,
) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """(per-member TD losses [M], d(sum of losses)/d weights.l [M, in, out] per layer), as
    `td_losses(...).sum().backward()` computes them; online/target hold the weights by state-dict name.
    `args`: this population's `Arguments` with its target weights (built from the dicts when not
    given); the losses and gradients returned are then its buffers, which the next call overwrites."""
    kwargs = td_update_arguments(net, online, target, buffers, batch, gamma, encoding, args)
    if library().snn_td_update(**kwargs) != 0:
        raise ValueError("an action index is outside the network's outputs")
    return kwargs["losses"], kwargs["grad"].arrays
