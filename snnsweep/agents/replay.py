"""Replay memory for a population: one independent ring buffer per member, stored as stacked tensors.

Each member writes only its own slot and samples with its own random stream, so a member's
minibatches do not depend on which other members share the population.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

FLOAT_BYTES = 4


def replay_bytes(members: int, capacity: int, obs_dim: int, act_dim: int) -> int:
    """Memory the buffers take: obs and next_obs, action, reward and done flag, float32."""
    return members * capacity * (2 * obs_dim + act_dim + 2) * FLOAT_BYTES


class PopulationReplay:
    """P ring buffers of `capacity` transitions (obs, action, reward, next_obs, terminated)."""

    def __init__(
        self,
        seeds: Sequence[int],
        capacity: int,
        obs_dim: int,
        act_dim: int,
        action_dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
    ) -> None:
        self.num_members = len(seeds)
        self.capacity = int(capacity)
        P, C = self.num_members, self.capacity
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.obs = torch.zeros(P, C, obs_dim, device=self.device)
        self.next_obs = torch.zeros(P, C, obs_dim, device=self.device)
        self.action = torch.zeros((P, C, act_dim) if act_dim else (P, C), dtype=action_dtype, device=self.device)
        self.reward = torch.zeros(P, C, device=self.device)
        self.terminated = torch.zeros(P, C, device=self.device)
        self.position = np.zeros(P, dtype=np.int64)
        self.size = np.zeros(P, dtype=np.int64)
        self.rngs = [np.random.default_rng(int(s)) for s in seeds]

    def add(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        reward: torch.Tensor,
        next_obs: torch.Tensor,
        terminated: torch.Tensor,
        members: np.ndarray | None = None,
    ) -> None:
        """Store one transition for each member in `members` (all when None); inputs are [len(members), ...]."""
        rows = np.arange(self.num_members) if members is None else np.asarray(members)
        if rows.size == 0:
            return
        pos = self.position[rows]
        r = torch.as_tensor(rows, device=self.device)
        p = torch.as_tensor(pos, device=self.device)
        self.obs[r, p] = obs.to(self.device, self.obs.dtype)
        self.next_obs[r, p] = next_obs.to(self.device, self.obs.dtype)
        self.action[r, p] = action.to(self.device, self.action.dtype)
        self.reward[r, p] = reward.to(self.device, torch.float32)
        self.terminated[r, p] = terminated.to(self.device, torch.float32)
        self.position[rows] = (pos + 1) % self.capacity
        self.size[rows] = np.minimum(self.size[rows] + 1, self.capacity)

    def sample_indices(self, batch_size: int, members: np.ndarray) -> np.ndarray:
        """[len(members), batch] indices, uniform with replacement over each member's filled slots."""
        return np.stack([self.rngs[m].integers(0, self.size[m], batch_size) for m in members])

    def sample(self, batch_size: int, members: np.ndarray | None = None) -> dict[str, torch.Tensor]:
        """One minibatch per member, stacked: obs [M, B, obs_dim], action, reward [M, B], next_obs, terminated."""
        rows = np.arange(self.num_members) if members is None else np.asarray(members)
        idx = torch.as_tensor(self.sample_indices(batch_size, rows), device=self.device)
        r = torch.as_tensor(rows, device=self.device).unsqueeze(1)
        return {
            "obs": self.obs[r, idx],
            "action": self.action[r, idx],
            "reward": self.reward[r, idx],
            "next_obs": self.next_obs[r, idx],
            "terminated": self.terminated[r, idx],
        }
