"""One environment step of a CartPole DQN population in native code (`snnsweep/native/cartpole_step.cpp`).

At a step of a few members, the Python of epsilon-greedy, the batched CartPole, the replay write
and the counters costs ten times the network's forward: some eighty numpy calls of a microsecond
each. The native step does all of it in one call, with the same arithmetic in the same order
(float64 state, glibc's cos / sin as gymnasium's math module), so a member's numbers do not
change; `snnsweep.agents.dqn.DQNPopulation.step`'s numpy path stays the reference and the
fallback. It reads and writes the population's own arrays in place (they never move while it
trains). What needs a random generator stays in Python: refilling the exploration blocks, and
resetting the members whose episodes ended.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from snnsweep.agents import native_update
from snnsweep.envs.cartpole import PHYSICS, REWARD, BatchedCartPole

if TYPE_CHECKING:
    from snnsweep.agents.dqn import DQNPopulation


class NativeStep:
    """Binds the kernel to one population's arrays; `__call__` runs one step of its working members."""

    def __init__(self, pop: DQNPopulation) -> None:
        s, env, replay, streams = pop.settings, pop.env, pop.replay, pop.streams
        self.lib = native_update.library()
        self.layers = pop.spike_totals.shape[1] if s.network == "snn" else 0
        # everything but the working members, their actions and the outputs: the population's own
        # arrays, which never move while it trains (the boundary checks them at every call)
        self.fixed = dict(
            P=len(pop.members), uv=streams.block, uv_pos=streams.pos, block=streams.BLOCK, epsilon=pop.epsilon,
            eps_end=float(s.eps_end), eps_decay=float(s.eps_decay), actions=int(env.num_actions),
            state=env.state, elapsed=env.elapsed, max_steps=int(env.max_steps), physics=PHYSICS,
            reward=float(np.float32(REWARD)),  # the float32 reward the numpy path adds
            obs=pop.obs, episode_return=pop.episode_return, replay=replay.host_rows,
            capacity=int(replay.capacity), columns=int(replay.host_rows.shape[-1]),
            position=replay.position, size=replay.size, truncation_as_terminal=int(s.truncation_as_terminal),
            spike_totals=pop.spike_totals if self.layers else np.zeros((len(pop.members), 0)), layers=self.layers,
        )
        self.env, self.obs, self.streams = env, pop.obs, streams

    @staticmethod
    def applies(pop: DQNPopulation) -> bool:
        """CPU replay of CartPole rows (observation, next observation, one action column, reward, done)
        and the library built here (else the numpy path, silently: the native update's notice already
        says why)."""
        replay = pop.replay
        return (pop.settings.native_update and isinstance(pop.env, BatchedCartPole) and replay.host_rows is not None
                and replay.obs_dim == BatchedCartPole.observation_size and replay.width == 1
                and native_update.unavailable_reason() is None)

    def __call__(self, rows: np.ndarray, greedy: torch.Tensor, spikes: torch.Tensor | None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(actions, terminated, truncated) [M] for working members `rows` acting on `greedy` [M]
        (spikes [M, L] of the inference that chose them); the members whose episodes ended start
        their next one here."""
        M = rows.size
        rows = np.ascontiguousarray(rows, dtype=np.int64)
        self.streams.refill(rows)  # the kernel reads one draw per member and step from the blocks
        greedy = greedy.detach().cpu().to(torch.int64).contiguous()
        if self.layers:
            spikes = spikes.detach().cpu().to(torch.float32).contiguous()
        action, ended = np.empty(M, dtype=np.int64), np.empty(M, dtype=np.uint8)
        count = self.lib.cartpole_dqn_step(**self.fixed, M=M, rows=rows, greedy=greedy,
                                           spikes=spikes if self.layers else None, action=action, ended=ended)
        if count < 0:
            raise ValueError("the native step was given a member outside the population or one with no draw left")
        terminated, truncated = (ended & 1).astype(bool), (ended & 2).astype(bool)
        if count:  # the next episode's start, drawn from the member's own generator as BatchedCartPole.step does
            done = rows[ended != 0]
            self.env.reset_members(done)
            self.obs[done] = self.env.state[done]
        return action, terminated, truncated
