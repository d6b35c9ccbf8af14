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

from snnsweep.agents.common import METRIC_WINDOW, MemberResult, paper_metrics, state_dict_bytes
from snnsweep.agents.dqn.algorithm import (
    REPLAY_STREAM,
    DQNMember,
    ExplorationStreams,
    adam,
    apply_gradients,
    build_q_network,
    copy_target,
    member_seeds,
)
from snnsweep.agents.dqn.backends import Backends, choose_backends
from snnsweep.agents.replay import PopulationReplay
from snnsweep.agents.settings import DQNSettings
from snnsweep.envs import make_cartpole
from snnsweep.snn import encode


class WorkingSet:
    """The members still training: their rows of the online parameters, target copies and Adam state.

    `backends`: who computes action selection and the update (`choose_backends` picks them when not given).
    """

    def __init__(self, net: nn.Module, settings: DQNSettings, device: torch.device | str,
                 backends: Backends | None = None) -> None:
        self.net = net
        self.settings = settings
        self.rows = np.arange(net.num_members)  # member ids, in row order
        self.params = {n: p.detach().to(device).clone().requires_grad_(True) for n, p in net.named_parameters()}
        self.buffers = {n: b.to(device).clone() for n, b in net.named_buffers()}
        self.target = {n: p.detach().clone() for n, p in self.params.items()}
        self.optimizer = adam(self.params.values(), settings.lr)
        self.backends = backends or choose_backends(settings, net, device)

    @property
    def compiled(self) -> bool:
        return self.backends.compiled

    @property
    def compile_s(self) -> float | None:
        return self.backends.compile_s

    def online(self) -> dict[str, torch.Tensor]:
        return {**self.params, **self.buffers}

    def act(self, x: torch.Tensor, record: str | None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Greedy actions [M] for encoded observations [M, 1, obs'], and spikes per member per layer [M, L]."""
        return self.backends.action_selection.act(self, x, record)

    def update(self, batch: dict[str, torch.Tensor]) -> np.ndarray:
        """One Adam step on the summed losses; returns per-member health (loss finite) [M].

        Weights that turn non-finite make the member's next loss non-finite; a member's weights are
        checked once more when it finishes (`DQNPopulation._finish`), which spares a pass over all
        weights at every update.
        """
        losses, grads = self.backends.update.losses_and_gradients(self, batch)
        apply_gradients(self.optimizer, self.params, grads)
        return np.isfinite(losses.detach().cpu().numpy())

    def copy_target(self) -> None:
        copy_target(self.params, self.target)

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
        self.backends.rows_changed(self)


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
        self.epsilon = np.full(P, s.eps_start)
        self.episode_return = np.zeros(P)
        self.returns: list[list[float]] = [[] for _ in range(P)]
        self.updates = np.zeros(P, dtype=np.int64)
        self.spike_totals = np.zeros((P, len(s.hidden)))  # float64: counts stay exact over a million steps
        self.best: list[tuple[float, int, dict[str, torch.Tensor]] | None] = [None] * P  # (average, episode, state)
        self.results: list[MemberResult | None] = [None] * P
        self.obs = self.env.observations()
        net = build_q_network(s, members)
        # who computes action selection, the update and the environment step (recorded in every result)
        self.backends = choose_backends(s, net, self.device, population=self)
        self.work = WorkingSet(net, s, self.device, self.backends)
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
        terminated, truncated = self.backends.env_step.env_step(self, obs, greedy, counts)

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
            compiled=self.work.compiled, compile_s=self.work.compile_s, backends=self.backends.record(),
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
    backends: dict[str, str | None],
) -> MemberResult:
    """Member `member`'s MemberResult: `state` its final weights (None if it failed), `best` (average, episode,
    state) of its best 100-episode window, `spikes` its hidden layers' spike totals over `env_steps` steps,
    `backends` which backend computed each part (`Backends.record`)."""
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
            **backends, "population_size": population,
            "updates": updates, "final_epsilon": epsilon,
            "best_checkpoint_episode": best[1] if best is not None else None,
        },
        checkpoint=state_dict_bytes(state) if state is not None else None,  # the final weights
        artifacts={"best.pt": state_dict_bytes(best[2])} if best is not None else {},
    )
