"""DQN on CartPole for a population of Q-networks (spiking or ReLU): the algorithm, in torch.

Read it top to bottom like CleanRL's dqn.py: the members, the Q-network, the TD target and the
loss, exploration, the environment step and the update. This is the reference: every backend
(`backends.py`: the torch backend, eager or compiled, chunked, bf16; the native kernels) computes
these numbers, and tests/agents/test_dqn_backends.py holds each of them to it. `population.py` runs them
for a population (the working set of still-training members, `train_population`).

Population layout: every member has its own CartPole, replay buffer, epsilon, counters and random
streams, but all members act through one batched forward ([P, B, obs'] -> [P, B, 2]), step one
vectorised CartPole, and learn through one batched update whose loss is the sum of the members'
losses, so member k's gradient depends on member k alone and its numbers are exactly those it
would get training alone. The deviations from the published code (github mahmoudakl/dsrl,
src/dqn_agent.py) are listed in docs/DQN.md.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn
from torch.func import functional_call

from snnsweep.agents.ann import PopulationMLP
from snnsweep.agents.settings import DQNSettings
from snnsweep.envs import BatchedCartPole
from snnsweep.snn import Membrane, SpikingNetwork, encode, encoded_size

if TYPE_CHECKING:
    from snnsweep.agents.dqn.population import DQNPopulation

MATMUL_DTYPES = {"float32": None, "bfloat16": torch.bfloat16}  # keys: settings.MATMUL_DTYPE_NAMES
EXPLORE_STREAM, REPLAY_STREAM = 1, 2  # sub-streams of a member's seed (its env uses the seed itself)


@dataclass(frozen=True)
class DQNMember:
    """One grid point and seed: its membrane parameters (None for the ANN) and its seed."""

    membrane: Membrane | None
    seed: int


def member_seeds(members: Sequence[DQNMember], stream: int) -> list[int]:
    return [int(np.random.SeedSequence([m.seed, stream]).generate_state(1)[0]) for m in members]


# --- the Q-network ---------------------------------------------------------------------------------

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


# --- the TD target and the loss --------------------------------------------------------------------

def td_target(net: nn.Module, target: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], gamma: float,
              encoding: str) -> torch.Tensor:
    """y = r + gamma * max_a' Q_target(s', a') * (1 - done) [M, B], without a graph."""
    with torch.no_grad():
        q_next, _ = q_forward(net, target, encode(batch["next_obs"], encoding))
        return batch["reward"] + gamma * q_next.max(dim=-1).values * (1.0 - batch["terminated"])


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
    y = td_target(net, target, batch, gamma, encoding)
    return (q_taken - y).pow(2).mean(dim=1)


# --- exploration -----------------------------------------------------------------------------------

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


# --- the environment step --------------------------------------------------------------------------

def env_step(pop: DQNPopulation, obs: np.ndarray, greedy: torch.Tensor, counts: torch.Tensor | None
             ) -> tuple[np.ndarray, np.ndarray]:
    """Everything of a step after action selection, for the working members: epsilon-greedy, the
    environment, the replay write and the counters, in numpy; (terminated, truncated) [M].
    `obs` [M, 4] the observations the members acted on, `greedy` [M] their greedy actions,
    `counts` [M, L] the spikes of that inference (None for the ANN)."""
    s, rows = pop.settings, pop.work.rows
    if counts is not None:
        pop.spike_totals[rows] += counts.cpu().numpy()
    u, v = pop.streams.draw(rows)
    explore = (v * pop.env.num_actions).astype(np.int64)
    actions = np.where(u > pop.epsilon[rows], greedy.cpu().numpy(), explore)
    out = pop.env.step(actions, rows)
    done_flag = out.terminated | out.truncated if s.truncation_as_terminal else out.terminated
    pop.replay.add(obs, actions, out.reward, out.next_obs, done_flag, members=rows)
    pop.obs[rows] = out.obs
    pop.episode_return[rows] += out.reward
    pop.epsilon[rows] = np.maximum(s.eps_end, pop.epsilon[rows] * s.eps_decay)
    return out.terminated, out.truncated


# --- the update ------------------------------------------------------------------------------------

def losses_and_gradients(net: nn.Module, params: dict[str, torch.Tensor], buffers: dict[str, torch.Tensor],
                         target: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], gamma: float,
                         encoding: str) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Per-member losses [M] and d(sum of losses)/d parameter, by name: what one update applies.
    (A parameter the loss does not reach, the first layer at T = 3 in the chip's timing, gets zeros.)"""
    leaves = {n: p.detach().requires_grad_(True) for n, p in params.items()}
    losses = td_losses(net, {**leaves, **buffers}, {**target, **buffers}, batch, gamma, encoding)
    losses.sum().backward()
    grads = {n: leaf.grad if leaf.grad is not None else torch.zeros_like(leaf) for n, leaf in leaves.items()}
    return losses.detach(), grads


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


def apply_gradients(optimizer: FusedAdam, params: dict[str, torch.Tensor], grads: dict[str, torch.Tensor]) -> None:
    """One Adam step of `params` along `grads` (by name)."""
    for n, p in params.items():
        if p.grad is not grads[n]:  # a backend may write into the same gradient buffers at every update
            p.grad = grads[n]
    optimizer.fused_step()


def copy_target(params: dict[str, torch.Tensor], target: dict[str, torch.Tensor]) -> None:
    """The hard target update: target <- online, every `target_every` steps."""
    with torch.no_grad():
        for n, p in params.items():
            target[n].copy_(p)
