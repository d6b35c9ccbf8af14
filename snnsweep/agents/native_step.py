"""One environment step of a CartPole DQN population in native code (`native/cartpole_step.cpp`).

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
from snnsweep.envs.cartpole import PHYSICS, BatchedCartPole

if TYPE_CHECKING:
    from snnsweep.agents.dqn import DQNPopulation

REPLAY_COLUMNS = 11  # obs (4), next obs (4), action, reward, done: PopulationReplay's row for CartPole


def _address(a: np.ndarray, dtype: type) -> int:
    if a.dtype != dtype or not a.flags.c_contiguous:
        raise ValueError(f"the native step needs contiguous {np.dtype(dtype).name} arrays, got {a.dtype}")
    return a.ctypes.data


class NativeStep:
    """Binds the kernel to one population's arrays; `__call__` runs one step of its working members."""

    def __init__(self, pop: DQNPopulation) -> None:
        s, env, replay, streams = pop.settings, pop.env, pop.replay, pop.streams
        self.lib = native_update.library()
        self.layers = pop.spike_totals.shape[1] if s.network == "snn" else 0
        self.fixed = (
            _address(streams.block, np.float64), _address(streams.pos, np.int64), streams.BLOCK,
            _address(pop.epsilon, np.float64), float(s.eps_end), float(s.eps_decay),
        )
        self.env_args = (_address(env.state, np.float64), _address(env.elapsed, np.int64), int(env.max_steps),
                         _address(PHYSICS, np.float64), _address(pop.obs, np.float32),
                         _address(pop.episode_return, np.float64), _address(replay.host_rows, np.float32),
                         int(replay.capacity), _address(replay.position, np.int64), _address(replay.size, np.int64),
                         int(s.truncation_as_terminal))
        self.totals = _address(pop.spike_totals, np.float64)
        self.env, self.obs, self.streams = env, pop.obs, streams

    @staticmethod
    def applies(pop: DQNPopulation) -> bool:
        """CPU replay of CartPole rows and the library built here (else the numpy path, silently: the
        native update's notice already says why)."""
        replay = pop.replay
        return (pop.settings.native_update and isinstance(pop.env, BatchedCartPole) and replay.host_rows is not None
                and replay.data.shape[-1] == REPLAY_COLUMNS and native_update.unavailable_reason() is None)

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
        count = self.lib.cartpole_dqn_step(
            M, rows.ctypes.data, *self.fixed, greedy.data_ptr(), *self.env_args,
            spikes.data_ptr() if self.layers else None, self.totals, self.layers, action.ctypes.data, ended.ctypes.data)
        terminated, truncated = (ended & 1).astype(bool), (ended & 2).astype(bool)
        if count:  # the next episode's start, drawn from the member's own generator as BatchedCartPole.step does
            done = rows[ended != 0]
            self.env.reset_members(done)
            self.obs[done] = self.env.state[done]
        return action, terminated, truncated
