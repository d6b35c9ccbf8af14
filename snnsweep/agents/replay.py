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
    """Memory the buffers take: obs and next_obs, action (one column for a discrete action), reward and
    done flag, float32."""
    return members * capacity * (2 * obs_dim + max(act_dim, 1) + 2) * FLOAT_BYTES


class PopulationReplay:
    """P ring buffers of `capacity` transitions (obs, action, reward, next_obs, terminated).

    All fields sit side by side in one float32 tensor [P, C, 2 obs + act + 2], so a minibatch of
    the whole population is one gather; sampled indices come from blocks of each member's uniform
    draws, so drawing them is one vectorised step for all members (a Generator call per member and
    update cost as much as the gathers).
    """

    BLOCK = 64  # minibatches of uniform draws taken from a member's stream at a time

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
        self.obs_dim, self.act_dim, self.action_dtype = obs_dim, act_dim, action_dtype
        self.width = max(act_dim, 1)
        # columns: obs, next_obs, action (width columns), reward, terminated
        self.data = torch.zeros(P, C, 2 * obs_dim + self.width + 2, device=self.device)
        self._host = self.data.numpy() if self.device.type == "cpu" else None  # the same memory, for `add`
        self.position = np.zeros(P, dtype=np.int64)
        self.size = np.zeros(P, dtype=np.int64)
        self.rngs = [np.random.default_rng(int(s)) for s in seeds]
        self._draws: np.ndarray | None = None  # [P, BLOCK * batch] uniform draws in [0, 1)
        self._drawn = np.zeros(P, dtype=np.int64)  # draws consumed from each member's block

    @property
    def host_rows(self) -> np.ndarray | None:
        """The buffer as a numpy array [P, C, columns] sharing the tensor's memory, None off the CPU: for
        native code that writes transitions in place (columns: obs, next_obs, action, reward, terminated)."""
        return self._host

    # the stored fields as views [P, C, ...] (for inspection; writes go through `add`)
    @property
    def obs(self) -> torch.Tensor:
        return self.data[..., : self.obs_dim]

    @property
    def next_obs(self) -> torch.Tensor:
        return self.data[..., self.obs_dim : 2 * self.obs_dim]

    @property
    def action(self) -> torch.Tensor:
        a = self.data[..., 2 * self.obs_dim : 2 * self.obs_dim + self.width]
        return a.squeeze(-1) if self.act_dim == 0 else a

    @property
    def reward(self) -> torch.Tensor:
        return self.data[..., 2 * self.obs_dim + self.width]

    @property
    def terminated(self) -> torch.Tensor:
        return self.data[..., 2 * self.obs_dim + self.width + 1]

    def add(
        self,
        obs: torch.Tensor | np.ndarray,
        action: torch.Tensor | np.ndarray,
        reward: torch.Tensor | np.ndarray,
        next_obs: torch.Tensor | np.ndarray,
        terminated: torch.Tensor | np.ndarray,
        members: np.ndarray | None = None,
    ) -> None:
        """Store one transition for each member in `members` (all when None); inputs are [len(members), ...],
        numpy arrays or tensors."""
        rows = np.arange(self.num_members) if members is None else np.asarray(members)
        if rows.size == 0:
            return
        pos = self.position[rows]
        n = rows.size
        fields = (obs, next_obs, action, reward, terminated)
        widths = (self.obs_dim, self.obs_dim, self.width, 1, 1)
        if self._host is not None:
            # on the CPU, one numpy scatter into the tensor's own memory: a tenth of the time of
            # torch's indexing at one environment step's few rows
            row = np.empty((n, self.data.shape[-1]), dtype=np.float32)
            start = 0
            for field, width in zip(fields, widths, strict=True):
                value = field.detach().cpu().numpy() if isinstance(field, torch.Tensor) else field
                row[:, start : start + width] = np.reshape(value, (n, width))
                start += width
            self._host[rows, pos] = row
        else:
            f32 = torch.float32
            self.data[torch.as_tensor(rows, device=self.device), torch.as_tensor(pos, device=self.device)] = torch.cat(
                [torch.as_tensor(f).to(self.device, f32).reshape(n, w) for f, w in zip(fields, widths, strict=True)],
                dim=1)
        self.position[rows] = (pos + 1) % self.capacity
        self.size[rows] = np.minimum(self.size[rows] + 1, self.capacity)

    def sample_indices(self, batch_size: int, members: np.ndarray) -> np.ndarray:
        """[len(members), batch] indices, uniform with replacement over each member's filled slots.

        Member m's indices are floor(u * size) for the next `batch_size` draws u of its own stream,
        whatever other members share the population.
        """
        members = np.asarray(members)
        block = self.BLOCK * batch_size
        if self._draws is None or self._draws.shape[1] != block:
            self._draws = np.empty((self.num_members, block))
            self._drawn[:] = block
        for m in members[self._drawn[members] + batch_size > block]:
            self._draws[m] = self.rngs[m].random(block)
            self._drawn[m] = 0
        cols = self._drawn[members, None] + np.arange(batch_size)
        u = self._draws[members[:, None], cols]
        self._drawn[members] += batch_size
        return np.minimum((u * self.size[members, None]).astype(np.int64), self.size[members, None] - 1)

    def state_dict(self) -> dict:
        """Everything but the stored rows (`filled_rows`): write positions, fill levels, the sampling streams
        and the block of draws not yet used, so that a restored buffer samples what this one would."""
        return {"position": self.position.copy(), "size": self.size.copy(),
                "rngs": [rng.bit_generator.state for rng in self.rngs],
                "draws": None if self._draws is None else self._draws.copy(), "drawn": self._drawn.copy()}

    def load_state_dict(self, state: dict) -> None:
        """Put back `state_dict()`; the rows go in through `filled_rows` (of the restored sizes)."""
        if len(state["rngs"]) != self.num_members or int(np.max(state["size"], initial=0)) > self.capacity:
            raise ValueError("the replay state is of another population or capacity")
        self.position[:] = state["position"]
        self.size[:] = state["size"]
        for rng, saved in zip(self.rngs, state["rngs"], strict=True):
            rng.bit_generator.state = saved
        self._draws = None if state["draws"] is None else np.array(state["draws"])
        self._drawn[:] = state["drawn"]

    def filled_rows(self, member: int, rows: int | None = None) -> torch.Tensor:
        """Member's first `rows` stored rows (default: the filled ones) [rows, columns], the buffer's own
        memory: what a snapshot writes, and where a restored one's rows go."""
        return self.data[member, : int(self.size[member]) if rows is None else rows]

    def sample(self, batch_size: int, members: np.ndarray | None = None) -> dict[str, torch.Tensor]:
        """One minibatch per member, stacked: obs [M, B, obs_dim], action, reward [M, B], next_obs, terminated."""
        rows = np.arange(self.num_members) if members is None else np.asarray(members)
        slots = rows[:, None] * self.capacity + self.sample_indices(batch_size, rows)
        o, w = self.obs_dim, self.width
        # one gather of whole rows from the flat [P * C, columns] view: index_select on one axis is
        # about 4x faster than indexing two axes at once at the paper's sizes
        columns = self.data.shape[-1]
        flat = torch.as_tensor(slots.reshape(-1), device=self.device)
        batch = self.data.view(-1, columns).index_select(0, flat).view(rows.size, batch_size, columns)
        action = batch[..., 2 * o : 2 * o + w]
        return {
            "obs": batch[..., :o],
            "action": (action.squeeze(-1) if self.act_dim == 0 else action).to(self.action_dtype),
            "reward": batch[..., 2 * o + w],
            "next_obs": batch[..., o : 2 * o],
            "terminated": batch[..., 2 * o + w + 1],
        }
