"""Who computes each part of a DQN step, and the one function that chooses.

A step has three parts: action selection (`act`), the update's losses and gradients
(`losses_and_gradients`; Adam's step is the algorithm's own), and the environment step
(`env_step`: epsilon-greedy, CartPole, the replay write, the counters). `algorithm.py` is the
reference; a backend computes the same numbers in its own way (tests/agents/test_dqn_backends.py holds
every backend in `BACKENDS` to it):

- `TorchBackend`: the reference functions themselves, eager or torch.compile'd, the update taken
  chunk by chunk (`member_chunks`), in the network's matmul dtype (float32 or bfloat16); its
  environment step is the reference's numpy step.
- `NativeBackend`: the native kernels (`snnsweep.agents.native_update`, `snnsweep.agents.native_step`):
  action selection and the update of CPU float32 spiking networks, CartPole's environment step for
  every network. It needs no compile.

`choose_backends` picks the backend of every part for one population, prints one notice line where
a part falls back from the backend the settings asked for, and its `record()` goes into every
member's result.
"""
from __future__ import annotations

import functools
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import numpy as np
import torch
from torch import nn

from snnsweep.agents import compiling, native_update
from snnsweep.agents.dqn.algorithm import env_step, greedy_actions, td_losses
from snnsweep.agents.native_step import NativeStep
from snnsweep.agents.settings import DQNSettings

if TYPE_CHECKING:
    from snnsweep.agents.dqn.population import DQNPopulation, WorkingSet

PARTS = ("action_selection", "update", "env_step")  # the result's keys, one per part
# "auto" compiles when members x episodes reaches this: the training then outlasts the 15-50 s compile
AUTO_COMPILE_MEMBER_EPISODES = 2000


class Backend:
    """One way to compute the parts of a step. An instance serves one working set (and its
    population): it may keep state that follows the working set's rows (`rows_changed`)."""

    name: ClassVar[str]

    @property
    def exact(self) -> tuple[str, ...]:
        """The parts this backend computes bit for bit as the reference does (the others: to float rounding)."""
        return ()

    @classmethod
    def applies(cls, part: str, net: nn.Module, device: torch.device, population: DQNPopulation | None) -> bool:
        """Whether this backend computes `part` for this network, device and population."""
        raise NotImplementedError

    def act(self, work: WorkingSet, x: torch.Tensor, record: str | None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Greedy actions [M] for encoded observations [M, 1, obs'], and spikes per member per layer [M, L]."""
        raise NotImplementedError

    def losses_and_gradients(self, work: WorkingSet, batch: dict[str, torch.Tensor]
                             ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Per-member losses [M] and d(sum of losses)/d parameter by name, for the working set's rows."""
        raise NotImplementedError

    def env_step(self, pop: DQNPopulation, obs: np.ndarray, greedy: torch.Tensor, counts: torch.Tensor | None
                 ) -> tuple[np.ndarray, np.ndarray]:
        """`algorithm.env_step`'s arithmetic for the working members; (terminated, truncated) [M]."""
        raise NotImplementedError

    def rows_changed(self, work: WorkingSet) -> None:
        """The working set replaced its tensors with fewer rows (`WorkingSet.keep`)."""

    @property
    def compiled(self) -> bool:
        return False

    @property
    def compile_s(self) -> float | None:
        return None


def member_chunks(count: int, size: int, pad: bool) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Rows of the working set per update call: (row index [C], loss weight [C]) per chunk.

    Chunks hold `size` members (size 0: all of them at once). With `pad`, while at least `size`
    members train every chunk has exactly `size` rows, so a compiled update keeps one shape: the
    last chunk is filled with rows other chunks already cover, weighted 0 so each member's loss
    counts once. Below `size` members the one chunk is just the members (padding would compute
    rows nobody needs): the compiled update then recompiles once with a symbolic member axis
    (torch's automatic dynamic shapes) and every smaller population reuses that graph.
    """
    size = count if size <= 0 else size
    chunks = []
    for start in range(0, count, size):
        rows = torch.arange(start, min(start + size, count))
        weight = torch.ones(rows.numel())
        if pad and rows.numel() < size <= count:
            fill = torch.arange(size - rows.numel()) % count
            rows, weight = torch.cat([rows, fill]), torch.cat([weight, torch.zeros(fill.numel())])
        chunks.append((rows, weight))
    return chunks


class TorchBackend(Backend):
    """The reference functions, eager or compiled; the update chunk by chunk (`member_chunks`).

    `chunk`: members per update call (0: the whole working set), fixed for the whole training, so
    a compiled update keeps one shape (`choose_backends` caps it at the starting population).
    `pad`: pad the last chunk to `chunk` rows (default: when compiled).
    """

    name = "torch"

    def __init__(self, compile_: bool = False, chunk: int = 0, pad: bool | None = None) -> None:
        self.loss_fn = compiling.CompiledOrEager(td_losses, compile_)
        # action selection takes every working member at once; torch's automatic dynamic shapes make
        # the first member leaving recompile once with a symbolic member axis, later departures reuse it
        self.act_fn = compiling.CompiledOrEager(greedy_actions, compile_)
        self.chunk, self.pad = chunk, pad
        self._chunks: list[tuple[torch.Tensor, torch.Tensor]] | None = None

    @classmethod
    def applies(cls, part: str, net: nn.Module, device: torch.device, population: DQNPopulation | None) -> bool:
        return True

    @property
    def exact(self) -> tuple[str, ...]:
        return ("env_step",) if self.compiled else PARTS  # inductor's fused kernels round differently

    @property
    def compiled(self) -> bool:
        return self.loss_fn.active or self.act_fn.active

    @property
    def compile_s(self) -> float | None:
        return compiling.compile_seconds(self.loss_fn, self.act_fn)

    def act(self, work: WorkingSet, x: torch.Tensor, record: str | None) -> tuple[torch.Tensor, torch.Tensor | None]:
        return self.act_fn(work.net, work.online(), x, record)

    def chunks(self, work: WorkingSet) -> list[tuple[torch.Tensor, torch.Tensor]]:
        if self._chunks is None:
            pad = self.loss_fn.active if self.pad is None else self.pad
            self._chunks = member_chunks(work.rows.size, self.chunk or work.rows.size, pad)
        return self._chunks

    def rows_changed(self, work: WorkingSet) -> None:
        self._chunks = None

    def losses_and_gradients(self, work: WorkingSet, batch: dict[str, torch.Tensor]
                             ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Chunk by chunk: a member's gradient depends on its own rows alone, so chunking changes no
        member's numbers (`algorithm.losses_and_gradients` is the same sum in one call)."""
        s = work.settings
        device = next(iter(work.params.values())).device
        grads = {n: torch.zeros_like(p) for n, p in work.params.items()}
        losses = torch.zeros(work.rows.size, device=device)
        for rows, weight in self.chunks(work):
            rows, weight = rows.to(device), weight.to(device)
            leaves = {n: p.detach().index_select(0, rows).requires_grad_(True) for n, p in work.params.items()}
            buffers = {n: b.index_select(0, rows) for n, b in work.buffers.items()}
            target = {n: t.index_select(0, rows) for n, t in work.target.items()}
            part = {k: v.index_select(0, rows) for k, v in batch.items()}
            chunk_losses = self.loss_fn(work.net, {**leaves, **buffers}, {**target, **buffers}, part, s.gamma, s.encoding)
            (chunk_losses * weight).sum().backward()
            for n, leaf in leaves.items():
                if leaf.grad is not None:  # None: the loss does not reach it (T = 3 in the chip's timing): zero
                    grads[n].index_add_(0, rows, leaf.grad)
            losses.index_add_(0, rows, chunk_losses.detach() * weight)
        return losses, grads

    def env_step(self, pop: DQNPopulation, obs: np.ndarray, greedy: torch.Tensor, counts: torch.Tensor | None
                 ) -> tuple[np.ndarray, np.ndarray]:
        return env_step(pop, obs, greedy, counts)


class NativeBackend(Backend):
    """The native kernels: `native_update`'s action selection and update (CPU float32 spiking
    networks), `native_step`'s CartPole step (every network whose replay is on the CPU)."""

    name = "native"

    def __init__(self) -> None:
        self._arguments: native_update.Arguments | None = None
        self._step: NativeStep | None = None

    @classmethod
    def applies(cls, part: str, net: nn.Module, device: torch.device, population: DQNPopulation | None) -> bool:
        if part == "env_step":
            return population is not None and NativeStep.applies(population)
        return native_update.applies(net, device)

    @property
    def exact(self) -> tuple[str, ...]:
        return ("env_step",)  # the kernels' sums run in their own fixed order

    def arguments(self, work: WorkingSet) -> native_update.Arguments:
        """The kernels' pointers into the working set's tensors, built once per set of rows: the
        weights change in place (Adam, target copies), only `WorkingSet.keep` replaces them."""
        if self._arguments is None:
            self._arguments = native_update.Arguments(work.net, work.params, work.buffers, work.target, in_place=True)
        return self._arguments

    def rows_changed(self, work: WorkingSet) -> None:
        self._arguments = None  # it points into the tensors just replaced

    def act(self, work: WorkingSet, x: torch.Tensor, record: str | None) -> tuple[torch.Tensor, torch.Tensor | None]:
        if record not in (None, "counts"):  # a raster: only the torch forward records one
            return greedy_actions(work.net, work.online(), x, record)
        actions, spikes = native_update.greedy_actions(work.net, work.online(), x, self.arguments(work))
        return actions, spikes if record else None

    def losses_and_gradients(self, work: WorkingSet, batch: dict[str, torch.Tensor]
                             ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        s = work.settings
        losses, weight_grads = native_update.td_update(work.net, work.params, work.target, work.buffers, batch,
                                                       s.gamma, s.encoding, args=self.arguments(work))
        return losses, {f"weights.{i}": g for i, g in enumerate(weight_grads)}

    def env_step(self, pop: DQNPopulation, obs: np.ndarray, greedy: torch.Tensor, counts: torch.Tensor | None
                 ) -> tuple[np.ndarray, np.ndarray]:
        if self._step is None:  # bound at the first step: it reads the population's arrays in place
            self._step = NativeStep(pop)
        _, terminated, truncated = self._step(pop.work.rows, greedy, counts)
        return terminated, truncated


# every backend, by name: the parity suite runs each of them against the reference
BACKENDS: dict[str, type[Backend]] = {"torch": TorchBackend, "native": NativeBackend}


@dataclass
class Backends:
    """The backend of each part of one working set's steps (`env_step` None: a working set alone)."""

    action_selection: Backend
    update: Backend
    env_step: Backend | None = None

    def distinct(self) -> Iterator[Backend]:
        seen: list[Backend] = []
        for b in (self.action_selection, self.update, self.env_step):
            if b is not None and all(b is not s for s in seen):
                seen.append(b)
                yield b

    def rows_changed(self, work: WorkingSet) -> None:
        for b in self.distinct():
            b.rows_changed(work)

    @property
    def compiled(self) -> bool:
        return any(b.compiled for b in self.distinct())

    @property
    def compile_s(self) -> float | None:
        seconds = [b.compile_s for b in self.distinct() if b.compile_s is not None]
        return sum(seconds) if seconds else None

    def record(self) -> dict[str, str | None]:
        """Which backend computed each part (the result's extra)."""
        return {part: getattr(self, part).name if getattr(self, part) is not None else None for part in PARTS}


def choose_backends(settings: DQNSettings, net: nn.Module, device: torch.device | str,
                    population: DQNPopulation | None = None) -> Backends:
    """The backend of every part for one working set (and its population's environment step).

    `settings.native_update` asks for the native kernels wherever they apply (`NativeBackend.applies`:
    the update and action selection of CPU float32 spiking networks, CartPole's step of every
    CPU population); the other parts, and every part where the kernels cannot build here, run on the
    torch backend, which `settings.compile` compiles where it pays (a population of members x
    episodes >= AUTO_COMPILE_MEMBER_EPISODES; a working set alone compiles only with compile = true).
    A fallback prints one notice line saying why: the kernels cannot build (once per process), or
    torch.compile cannot run.
    """
    device = torch.device(device)
    native = NativeBackend() if settings.native_update and _native_runs_on(device) else None
    parts = {p: "native" if native is not None and NativeBackend.applies(p, net, device, population) else "torch"
             for p in PARTS if p != "env_step" or population is not None}
    torch_backend = None
    if "torch" in (parts["action_selection"], parts["update"]):
        pays = population is not None and net.num_members * settings.episodes >= AUTO_COMPILE_MEMBER_EPISODES
        compile_, reason = compiling.decide(settings.compile, pays, device)
        if reason:
            compiling.notice(reason)
        if compile_:  # one long-lived worker compiles for many population shapes: do not fall back to eager
            torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 64)
        members = net.num_members
        torch_backend = TorchBackend(compile_, min(settings.member_chunk or members, members))
    # the environment step has nothing to compile: a backend of its own where it is torch's
    by_name = {"native": native, "torch": torch_backend}
    step = None
    if "env_step" in parts:
        step = native if parts["env_step"] == "native" else torch_backend or TorchBackend()
    return Backends(by_name[parts["action_selection"]], by_name[parts["update"]], step)


def _native_runs_on(device: torch.device) -> bool:
    """Whether the native kernels can run for a population on `device`: CPU only, and the library
    builds here (where it cannot, one notice line, once per process)."""
    reason = native_update.unavailable_reason() if device.type == "cpu" else "not a CPU"
    if reason is not None and device.type == "cpu":
        _notice_once(reason)
    return reason is None


@functools.cache
def _notice_once(reason: str) -> None:
    compiling.notice(f"the native kernels cannot run here ({reason}); the update, action selection and "
                     "environment step run on the torch path")
