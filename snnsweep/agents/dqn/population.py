"""A population of DQN members trained in lockstep (`DQNPopulation`) and `train_population`.

The algorithm, the reference arithmetic, is in `algorithm.py`; here is what runs it: the working set
of still-training members (their rows of the online parameters, target copies and Adam moments),
one environment step for every working member, an update when due, and each member's result.

All members start together and take one environment step per loop iteration, so their step
counters agree and they learn and copy their target networks at the same steps. Members that
finish their episode budget (or diverge) leave the working set: their rows are sliced out of the
parameters, target copies and Adam moments, so they stop costing compute and, unlike a
zero-gradient mask, Adam's momentum can no longer move their weights.
"""
from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict

import numpy as np
import torch
from torch import nn

from snnsweep.agents import compiling, native_update
from snnsweep.agents.common import METRIC_WINDOW, MemberResult, paper_metrics, state_dict_bytes
from snnsweep.agents.dqn.algorithm import (
    REPLAY_STREAM,
    DQNMember,
    ExplorationStreams,
    adam,
    build_q_network,
    env_step,
    greedy_actions,
    member_seeds,
    td_losses,
)
from snnsweep.agents.native_step import NativeStep
from snnsweep.agents.replay import PopulationReplay
from snnsweep.agents.settings import DQNSettings
from snnsweep.envs import make_cartpole
from snnsweep.snn import encode

# "auto" compiles when members x episodes reaches this: the training then outlasts the 15-50 s compile
AUTO_COMPILE_MEMBER_EPISODES = 2000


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


class WorkingSet:
    """The members still training: their rows of the online parameters, target copies and Adam state."""

    def __init__(self, net: nn.Module, settings: DQNSettings, device: torch.device, compile_: bool = False) -> None:
        self.net = net
        self.settings = settings
        self.rows = np.arange(net.num_members)  # member ids, in row order
        self.params = {n: p.detach().to(device).clone().requires_grad_(True) for n, p in net.named_parameters()}
        self.buffers = {n: b.to(device).clone() for n, b in net.named_buffers()}
        self.target = {n: p.detach().clone() for n, p in self.params.items()}
        self.optimizer = adam(self.params.values(), settings.lr)
        if compile_:  # one long-lived worker compiles for many population shapes: do not fall back to eager
            torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 64)
        self.native = settings.native_update and native_update.usable(net, device)
        # the native kernels replace the loss's graph and action selection: nothing is left to compile
        self.loss_fn = compiling.CompiledOrEager(td_losses, compile_ and not self.native)
        # action selection takes every working member at once; torch's automatic dynamic shapes make
        # the first member leaving recompile once with a symbolic member axis, later departures reuse it
        self.act_fn = compiling.CompiledOrEager(greedy_actions, compile_ and not self.native)
        # one chunk size for the whole training (at most the starting population): one compiled shape
        self.chunk = min(settings.member_chunk or self.rows.size, self.rows.size)
        self._chunks = member_chunks(self.rows.size, self.chunk, pad=compile_)
        self._native_arguments: native_update.Arguments | None = None

    def native_arguments(self) -> native_update.Arguments:
        """The native kernels' pointers into this working set's tensors, built once per set of rows:
        the weights change in place (Adam, target copies), only `keep` replaces them."""
        if self._native_arguments is None:
            self._native_arguments = native_update.Arguments(self.net, self.params, self.buffers, self.target,
                                                             in_place=True)
        return self._native_arguments

    @property
    def compiled(self) -> bool:
        return self.loss_fn.active or self.act_fn.active

    @property
    def compile_s(self) -> float | None:
        return compiling.compile_seconds(self.loss_fn, self.act_fn)

    def online(self) -> dict[str, torch.Tensor]:
        return {**self.params, **self.buffers}

    def act(self, x: torch.Tensor, record: str | None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Greedy actions [M] for encoded observations [M, 1, obs'], and spikes per member per layer [M, L]."""
        if self.native and record in (None, "counts"):
            actions, spikes = native_update.greedy_actions(self.net, self.online(), x, self.native_arguments())
            return actions, spikes if record else None
        return self.act_fn(self.net, self.online(), x, record)

    def update(self, batch: dict[str, torch.Tensor]) -> np.ndarray:
        """One Adam step on the summed losses; returns per-member health (loss finite) [M].

        The loss and its gradient are taken chunk by chunk (`member_chunks`); a member's gradient
        depends on its own rows alone, so chunking changes no member's numbers. Weights that turn
        non-finite make the member's next loss non-finite; a member's weights are checked once more
        when it finishes (`DQNPopulation._finish`), which spares a pass over all weights at every update.
        """
        if self.native:
            losses, weight_grads = native_update.td_update(self.net, self.params, self.target, self.buffers, batch,
                                                           self.settings.gamma, self.settings.encoding,
                                                           args=self.native_arguments())
            grads = {f"weights.{i}": g for i, g in enumerate(weight_grads)}
        else:
            losses, grads = self._chunked_losses_and_grads(batch)
        for n, p in self.params.items():
            if p.grad is not grads[n]:  # the native kernel writes into the same buffers every update
                p.grad = grads[n]
        self.optimizer.fused_step()
        return np.isfinite(losses.detach().cpu().numpy())

    def _chunked_losses_and_grads(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The torch path: per-member losses [M] and gradients by parameter name, chunk by chunk."""
        s = self.settings
        device = next(iter(self.params.values())).device
        grads = {n: torch.zeros_like(p) for n, p in self.params.items()}
        losses = torch.zeros(self.rows.size, device=device)
        for rows, weight in self._chunks:
            rows, weight = rows.to(device), weight.to(device)
            leaves = {n: p.detach().index_select(0, rows).requires_grad_(True) for n, p in self.params.items()}
            buffers = {n: b.index_select(0, rows) for n, b in self.buffers.items()}
            target = {n: t.index_select(0, rows) for n, t in self.target.items()}
            part = {k: v.index_select(0, rows) for k, v in batch.items()}
            chunk_losses = self.loss_fn(self.net, {**leaves, **buffers}, {**target, **buffers}, part, s.gamma, s.encoding)
            (chunk_losses * weight).sum().backward()
            for n, leaf in leaves.items():
                if leaf.grad is not None:  # None: the loss does not reach it (T = 3 in the chip's timing): zero
                    grads[n].index_add_(0, rows, leaf.grad)
            losses.index_add_(0, rows, chunk_losses.detach() * weight)
        return losses, grads

    def copy_target(self) -> None:
        with torch.no_grad():
            for n, p in self.params.items():
                self.target[n].copy_(p)

    def member_state(self, position: int) -> dict[str, torch.Tensor]:
        """The state dict of the member in row `position`, with a member axis of 1 (loads into a P=1 network)."""
        return {n: t.detach()[position : position + 1] for n, t in self.online().items()}

    def keep(self, positions: np.ndarray) -> None:
        """Drop every row not in `positions`, from parameters, targets, buffers and Adam's moments alike."""
        idx = torch.as_tensor(positions, device=next(iter(self.params.values())).device)
        old_state = {n: self.optimizer.state.get(p, {}) for n, p in self.params.items()}
        self.params = {n: p.detach()[idx].clone().requires_grad_(True) for n, p in self.params.items()}
        self.buffers = {n: b[idx].clone() for n, b in self.buffers.items()}
        self.target = {n: t[idx].clone() for n, t in self.target.items()}
        self.optimizer = adam(self.params.values(), self.settings.lr)
        for n, p in self.params.items():
            st = old_state[n]
            if st:  # Adam's step count is shared: all members have taken the same number of updates
                self.optimizer.state[p] = {
                    "step": st["step"].clone(),
                    "exp_avg": st["exp_avg"][idx].clone(),
                    "exp_avg_sq": st["exp_avg_sq"][idx].clone(),
                }
        self.rows = self.rows[positions]
        self._chunks = member_chunks(self.rows.size, self.chunk, pad=self.loss_fn.active)
        self._native_arguments = None  # it points into the tensors just replaced


class DQNPopulation:
    """The training state of a population: envs, replay, streams, counters, working set; `step()` advances it."""

    def __init__(self, settings: DQNSettings, members: Sequence[DQNMember], device: torch.device | str | None = None):
        settings.validate()
        if not members:
            raise ValueError("a population needs at least one member")
        self.settings = s = settings
        self.members = list(members)
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        P = len(members)
        self.env = make_cartpole(s.env_id, [m.seed for m in members], s.fixed_start)
        self.replay = PopulationReplay(member_seeds(members, REPLAY_STREAM), s.replay_size,
                                       self.env.observation_size, 0, action_dtype=torch.long, device=self.device)
        self.streams = ExplorationStreams([m.seed for m in members])
        pays = P * s.episodes >= AUTO_COMPILE_MEMBER_EPISODES
        compile_, self.compile_notice = compiling.decide(s.compile, pays, self.device)
        if self.compile_notice:
            compiling.notice(self.compile_notice)
        self.work = WorkingSet(build_q_network(s, members), s, self.device, compile_)
        self.epsilon = np.full(P, s.eps_start)
        self.episode_return = np.zeros(P)
        self.returns: list[list[float]] = [[] for _ in range(P)]
        self.updates = np.zeros(P, dtype=np.int64)
        self.spike_totals = np.zeros((P, len(s.hidden)))  # float64: counts stay exact over a million steps
        self.best: list[tuple[float, int, dict[str, torch.Tensor]] | None] = [None] * P  # (average, episode, state)
        self.results: list[MemberResult | None] = [None] * P
        self.obs = self.env.observations()
        # the environment step in one native call where it applies (same numbers as the numpy path below)
        self.native_step = NativeStep(self) if NativeStep.applies(self) else None
        self.total_episodes, self.done_episodes = P * s.episodes, 0
        self.start = time.perf_counter()
        self.step_count = 0  # every working member's environment step count (they step together)

    @property
    def training(self) -> bool:
        return bool(self.work.rows.size)

    def step(self) -> bool:
        """One environment step for every working member (and an update when due); True if an episode ended."""
        s, work, rows, dev = self.settings, self.work, self.work.rows, self.device
        self.step_count += 1
        step = self.step_count
        # act: one batched forward for all working members, epsilon-greedy with each member's own stream
        obs = self.obs[rows]
        x = encode(torch.from_numpy(obs).to(dev).unsqueeze(1), s.encoding)
        greedy, counts = work.act(x, "counts" if s.network == "snn" else None)
        if self.native_step is not None:
            _, terminated, truncated = self.native_step(rows, greedy, counts)
        else:
            terminated, truncated = env_step(self, obs, greedy, counts)

        leaving: dict[int, str | None] = {}  # position in the working set -> failure reason (None: finished)
        # learn every `learn_every` steps once a member holds more than a batch (the published condition)
        if step % s.learn_every == 0 and self.replay.size[rows[0]] > s.batch_size:
            healthy = work.update(self.replay.sample(s.batch_size, rows))
            self.updates[rows] += 1
            for pos in np.flatnonzero(~healthy):
                leaving[int(pos)] = f"loss or weights became NaN/inf at update {self.updates[rows[pos]]} (env step {step})"
            if step % s.target_every == 0:
                work.copy_target()

        ended = np.flatnonzero(terminated | truncated)
        for pos in ended:
            self._end_episode(int(pos), leaving)
        if leaving:
            for pos, error in leaving.items():
                self._finish(pos, error)
            work.keep(np.array([p for p in range(rows.size) if p not in leaving], dtype=np.int64))
        return bool(ended.size or leaving)

    def _end_episode(self, pos: int, leaving: dict[int, str | None]) -> None:
        m = int(self.work.rows[pos])
        returns = self.returns[m]
        returns.append(float(self.episode_return[m]))
        self.episode_return[m] = 0.0
        self.done_episodes += 1
        if len(returns) >= METRIC_WINDOW and pos not in leaving:
            # keep the weights of the best full 100-episode window (the published code saves its best average)
            # CartPole's returns are whole numbers: this sum is exact, so it equals np.mean's (6x its cost)
            average = sum(returns[-METRIC_WINDOW:]) / METRIC_WINDOW
            if self.best[m] is None or average > self.best[m][0]:
                # the weights copied; the membranes never change while training: their rows as they are
                state = {k: v.clone() if k in self.work.params else v for k, v in self.work.member_state(pos).items()}
                self.best[m] = (average, len(returns), state)
        if len(returns) == self.settings.episodes and pos not in leaving:
            leaving[pos] = None

    def _finish(self, pos: int, error: str | None) -> None:
        m = int(self.work.rows[pos])
        if error is None and not all(t.isfinite().all() for t in self.work.member_state(pos).values()):
            error = f"weights became NaN/inf by the end of training (env step {self.step_count})"
        if error:
            self.done_episodes += self.settings.episodes - len(self.returns[m])
        best = self.best[m]
        self.results[m] = _result(
            self.settings, self.members[m], population=len(self.members), returns=self.returns[m], error=error,
            reward_threshold=self.env.reward_threshold,
            state=None if error else self.work.member_state(pos), best=None if error or best is None else best,
            spikes=self.spike_totals[m], env_steps=self.step_count, updates=int(self.updates[m]),
            epsilon=float(self.epsilon[m]), wall_time=time.perf_counter() - self.start,
            compiled=self.work.compiled, compile_s=self.work.compile_s, native=self.work.native,
        )


def train_population(
    settings: DQNSettings,
    members: Sequence[DQNMember],
    progress: Callable[[int, int], None] | None = None,
    device: torch.device | str | None = None,
) -> list[MemberResult]:
    """Train every member for `settings.episodes` episodes; one MemberResult per member, in order."""
    settings.validate()
    if not members:
        return []
    population = DQNPopulation(settings, members, device)
    while population.training:
        if population.step() and progress is not None:
            progress(population.done_episodes, population.total_episodes)
    return [r for r in population.results if r is not None]


def _result(
    s: DQNSettings,
    member: DQNMember,
    *,
    population: int,
    returns: list[float],
    error: str | None,
    reward_threshold: float,
    state: dict[str, torch.Tensor] | None,
    best: tuple[float, int, dict[str, torch.Tensor]] | None,
    spikes: torch.Tensor,
    env_steps: int,
    updates: int,
    epsilon: float,
    wall_time: float,
    compiled: bool,
    compile_s: float | None,
    native: bool = False,
) -> MemberResult:
    """Member `member`'s MemberResult: `state` its final weights (None if it failed), `best` (average, episode,
    state) of its best 100-episode window, `spikes` its hidden layers' spike totals over `env_steps` steps."""
    metric, solved, to_solve = paper_metrics(returns, reward_threshold)
    rates: list[float] = []
    if s.network == "snn":
        # spikes per neuron per simulation step over every action-selection inference of training
        rates = [float(spikes[li]) / (env_steps * width * s.sim_time) for li, width in enumerate(s.hidden)]
    return MemberResult(
        status="failed" if error else "completed",
        error=error,
        episode_returns=list(returns),
        metric=metric,
        solved=solved,
        episodes_to_solve=to_solve,
        firing_rates=rates,
        wall_time_s=wall_time,
        env_steps=env_steps,
        extra={
            "network": s.network, "env_id": s.env_id, "seed": member.seed,
            "membrane": asdict(member.membrane) if member.membrane is not None else None,
            "sim_time": s.sim_time, "encoding": s.encoding, "timing": s.timing,
            "matmul_dtype": s.matmul_dtype, "compile": s.compile, "compiled": compiled, "compile_s": compile_s,
            "update": "native" if native else "torch", "population_size": population,
            "updates": updates, "final_epsilon": epsilon,
            "best_checkpoint_episode": best[1] if best is not None else None,
        },
        checkpoint=state_dict_bytes(state) if state is not None else None,  # the final weights
        artifacts={"best.pt": state_dict_bytes(best[2])} if best is not None else {},
    )
