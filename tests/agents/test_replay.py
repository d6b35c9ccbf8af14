"""The population replay: what `add` stores comes back from `sample`, a member's minibatches do
not depend on who else is in the population, and indices stay within the filled slots."""
from __future__ import annotations

import numpy as np
import torch

from snnsweep.agents.replay import PopulationReplay, replay_bytes


def fill(replay: PopulationReplay, members: np.ndarray, steps: int, obs_dim: int = 3) -> None:
    for t in range(steps):
        n = members.size
        value = torch.as_tensor(members, dtype=torch.float32).unsqueeze(1) * 1000 + t
        replay.add(value.repeat(1, obs_dim), torch.as_tensor(members % 2), torch.full((n,), float(t)),
                   value.repeat(1, obs_dim) + 0.5, torch.as_tensor(members == t % 3, dtype=torch.float32),
                   members=members)


def test_sample_returns_the_stored_transitions():
    replay = PopulationReplay([1, 2, 3], capacity=50, obs_dim=3, act_dim=0, action_dtype=torch.long)
    fill(replay, np.arange(3), 20)
    batch = replay.sample(16)
    assert batch["obs"].shape == (3, 16, 3) and batch["action"].dtype == torch.long
    step = batch["reward"]  # the step each sampled transition was stored at
    member = torch.arange(3).view(3, 1).float()
    torch.testing.assert_close(batch["obs"][..., 0], member * 1000 + step)
    torch.testing.assert_close(batch["next_obs"][..., 2], member * 1000 + step + 0.5)
    torch.testing.assert_close(batch["action"], (torch.arange(3) % 2).view(3, 1).expand(3, 16))
    torch.testing.assert_close(batch["terminated"], (member == step % 3).float())
    assert replay_bytes(3, 50, 3, 0) == replay.data.numel() * 4


def test_a_members_minibatches_do_not_depend_on_the_population():
    together = PopulationReplay([7, 8, 9], capacity=40, obs_dim=3, act_dim=0)
    alone = PopulationReplay([8], capacity=40, obs_dim=3, act_dim=0)
    fill(together, np.arange(3), 30)
    fill(alone, np.array([0]), 30)
    alone.data[0] = together.data[1]  # the same transitions for member 8
    for k in range(PopulationReplay.BLOCK + 5):  # past one block of draws: the refill follows the member's stream
        members = np.array([0, 1, 2]) if k % 2 else np.array([1])  # a changing working set
        idx = together.sample_indices(32, members)
        mine = idx[list(members).index(1)]
        np.testing.assert_array_equal(mine, alone.sample_indices(32, np.array([0]))[0])
        assert idx.min() >= 0 and idx.max() < 30


def test_indices_cover_the_filled_slots_uniformly():
    replay = PopulationReplay([5], capacity=100, obs_dim=1, act_dim=0)
    fill(replay, np.array([0]), 10, obs_dim=1)
    counts = np.bincount(replay.sample_indices(10_000, np.array([0]))[0], minlength=10)
    assert counts.size == 10 and counts.min() > 850 and counts.max() < 1150
