"""DQN on CartPole for a population of Q-networks (spiking or ReLU), trained together.

Read it top to bottom, CleanRL style: settings, members, the Q-network, the TD loss, the
working set of still-training members, and the training loop.

Population-native: every member has its own CartPole, replay buffer, epsilon, counters,
episode budget and random streams, but all members act through one batched forward per
environment step, step one vectorised CartPole, and learn through one batched update whose
loss is the sum of the members' losses (so member k's gradient depends on member k alone).
All members start together and take one environment step per loop iteration, so their step
counters agree and they learn and copy their target networks at the same steps; a member's
numbers are nevertheless exactly those it would get training alone.

Members that finish their episode budget (or diverge) leave the working set: their rows are
sliced out of the parameters, target copies and Adam moments, so they stop costing compute
and, unlike a zero-gradient mask, Adam's momentum can no longer move their weights.
The deviations from the published code (github mahmoudakl/dsrl, src/dqn_agent.py) are listed
in docs/DQN.md.
"""
from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn
from torch.func import functional_call

from snnsweep.agents import compiling, native_update
from snnsweep.agents.ann import PopulationMLP
from snnsweep.agents.common import METRIC_WINDOW, MemberResult, paper_metrics, state_dict_bytes
from snnsweep.agents.native_step import NativeStep
from snnsweep.agents.replay import PopulationReplay
from snnsweep.agents.settings import MEMBER_CHUNK, NETWORKS, DQNSettings  # noqa: F401  (re-exported)
from snnsweep.envs import BatchedCartPole, make_cartpole
from snnsweep.snn import Membrane, SpikingNetwork, encode, encoded_size

MATMUL_DTYPES = {"float32": None, "bfloat16": torch.bfloat16}  # keys: settings.MATMUL_DTYPE_NAMES
EXPLORE_STREAM, REPLAY_STREAM = 1, 2  # sub-streams of a member's seed (its env uses the seed itself)
# "auto" compiles when members x episodes reaches this: the training then outlasts the 15-50 s compile
AUTO_COMPILE_MEMBER_EPISODES = 2000


@dataclass(frozen=True)
class DQNMember:
    """One grid point and seed: its membrane parameters (None for the ANN) and its seed."""

    membrane: Membrane | None
    seed: int


def build_q_network(settings: DQNSettings, members: Sequence[DQNMember]) -> nn.Module:
    """The population's Q-networks, [P, B, obs'] -> [P, B, 2]; each member initialised from its seed.

    With one member this is also the network a member's checkpoint loads into.
    """
    sizes = [encoded_size(BatchedCartPole.observation_size, settings.encoding), *settings.hidden,
             BatchedCartPole.num_actions]
    seeds = [m.seed for m in members]
    dtype = MATMUL_DTYPES[settings.matmul_dtype]
    if settings.network == "ann":
        return PopulationMLP(sizes, seeds, matmul_dtype=dtype)
    if any(m.membrane is None for m in members):
        raise ValueError("every member of a spiking population needs a membrane")
    return SpikingNetwork(sizes, [m.membrane for m in members], seeds, settings.sim_time, settings.timing,
                          readout=settings.readout, weight_scale=settings.weight_scale, matmul_dtype=dtype)


def q_forward(net: nn.Module, tensors: dict[str, torch.Tensor], x: torch.Tensor, record: str | None = None):
    """Q-values of the rows held in `tensors` (parameters and buffers by state-dict name) -> (q, spikes or None)."""
    if isinstance(net, SpikingNetwork):
        return functional_call(net, tensors, (x,), {"record": record})
    return functional_call(net, tensors, (x,)), None


def td_losses(
    net: nn.Module,
    online: dict[str, torch.Tensor],
    target: dict[str, torch.Tensor],
    batch: dict[str, torch.Tensor],
    gamma: float,
    encoding: str,
) -> torch.Tensor:
    """Per-member mean squared TD error [M] (the published code's F.mse_loss, no Huber)."""
    q, _ = q_forward(net, online, encode(batch["obs"], encoding))
    q_taken = q.gather(-1, batch["action"].unsqueeze(-1)).squeeze(-1)
    with torch.no_grad():
        q_next, _ = q_forward(net, target, encode(batch["next_obs"], encoding))
        y = batch["reward"] + gamma * q_next.max(dim=-1).values * (1.0 - batch["terminated"])
    return (q_taken - y).pow(2).mean(dim=1)


@torch.no_grad()
def greedy_actions(
    net: nn.Module, tensors: dict[str, torch.Tensor], x: torch.Tensor, record: str | None
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """argmax_a Q [M] for one encoded observation per member [M, 1, obs'], and spike counts per layer [M, L]."""
    q, rec = q_forward(net, tensors, x, record)
    counts = torch.stack([c.sum(dim=1) for c in rec.counts], dim=1) if rec is not None else None
    return q[:, 0].argmax(dim=-1), counts


class ExplorationStreams:
    """Epsilon-greedy randomness from each member's own Generator, drawn in blocks to keep Python loops rare.

    Every environment step consumes exactly one (u, a) pair per member, so a member's draws do not
    depend on the population it trains in.
    """

    BLOCK = 1024

    def __init__(self, seeds: Sequence[int]) -> None:
        self.rngs = [np.random.default_rng(np.random.SeedSequence([int(s), EXPLORE_STREAM])) for s in seeds]
        self.block = np.empty((len(seeds), self.BLOCK, 2))
        self.pos = np.full(len(seeds), self.BLOCK)

    def refill(self, rows: np.ndarray) -> None:
        """A new block for each member in `rows` that has read all of its own."""
        for r in rows[self.pos[rows] == self.BLOCK]:
            self.block[r] = self.rngs[r].random((self.BLOCK, 2))
            self.pos[r] = 0

    def draw(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(u, v) per member in `rows`: act greedily where u > epsilon, else take action floor(v * actions)."""
        self.refill(rows)
        uv = self.block[rows, self.pos[rows]]
        self.pos[rows] += 1
        return uv[:, 0], uv[:, 1]


class FusedAdam(torch.optim.Adam):
    """torch's fused Adam (one pass, ~4x faster than foreach here), with `fused_step`: the step
    straight through its kernel once every parameter has its state. torch.optim's per-call
    bookkeeping around `step` (profiler scope, hooks, grouping by device, checks) costs 100 us an
    update, more than the kernel's update of a few members. The same kernel call torch.optim makes,
    so the same steps, bit for bit. Its lists are built at the first such step: replace a
    parameter's state before it (as `WorkingSet.keep` does), not after."""

    def __init__(self, params, lr: float) -> None:
        super().__init__(params, lr=lr, fused=True)
        self._direct: tuple[list[torch.Tensor], ...] | None = None

    @torch.no_grad()
    def fused_step(self) -> None:
        params = self.param_groups[0]["params"]
        grads = [p.grad for p in params]
        if self._direct is None:
            if not hasattr(torch, "_fused_adam_") or len(self.param_groups) != 1 or any(p not in self.state for p in params):
                self.step()  # the first step creates the moments
                return
            self._direct = tuple([self.state[p][k] for p in params] for k in ("exp_avg", "exp_avg_sq", "step"))
        if any(g is None for g in grads):  # torch.optim skips those parameters
            self.step()
            return
        group = self.param_groups[0]
        exp_avgs, exp_avg_sqs, steps = self._direct
        torch._foreach_add_(steps, 1)
        torch._fused_adam_(params, grads, exp_avgs, exp_avg_sqs, [], steps, amsgrad=False,
                           lr=group["lr"], beta1=group["betas"][0], beta2=group["betas"][1],
                           weight_decay=group["weight_decay"], eps=group["eps"], maximize=False)


def adam(params, lr: float) -> FusedAdam:
    """Adam with torch's defaults, fused (`FusedAdam`)."""
    return FusedAdam(params, lr)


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


def member_seeds(members: Sequence[DQNMember], stream: int) -> list[int]:
    return [int(np.random.SeedSequence([m.seed, stream]).generate_state(1)[0]) for m in members]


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
            terminated, truncated = self._numpy_step(obs, greedy, counts)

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

    def _numpy_step(self, obs: np.ndarray, greedy: torch.Tensor, counts: torch.Tensor | None
                    ) -> tuple[np.ndarray, np.ndarray]:
        """Everything of a step after action selection, in numpy: epsilon-greedy, the environment, the
        replay and the counters; (terminated, truncated) [M]. `NativeStep` does the same in one call."""
        s, rows = self.settings, self.work.rows
        if counts is not None:
            self.spike_totals[rows] += counts.cpu().numpy()
        u, v = self.streams.draw(rows)
        explore = (v * self.env.num_actions).astype(np.int64)
        actions = np.where(u > self.epsilon[rows], greedy.cpu().numpy(), explore)
        out = self.env.step(actions, rows)
        done_flag = out.terminated | out.truncated if s.truncation_as_terminal else out.terminated
        self.replay.add(obs, actions, out.reward, out.next_obs, done_flag, members=rows)
        self.obs[rows] = out.obs
        self.episode_return[rows] += out.reward
        self.epsilon[rows] = np.maximum(s.eps_end, self.epsilon[rows] * s.eps_decay)
        return out.terminated, out.truncated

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
