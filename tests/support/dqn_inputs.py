"""Test helper: DQN members and replay batches that several DQN test modules train or update on."""
from __future__ import annotations

import torch

from snnsweep.agents.dqn import DQNMember
from snnsweep.snn import Membrane

# three spiking members of different membranes and seeds, one of them randomised (sigma)
THREE_MEMBERS = [DQNMember(Membrane(0.5, 0.5, 0.2), seed=3), DQNMember(Membrane(0.8, 0.3, 0.5), seed=11),
                 DQNMember(Membrane(0.5, 0.6, 0.3, sigma=0.1), seed=12)]


def varied_members(count: int) -> list[DQNMember]:
    """`count` spiking members whose alpha, beta and threshold all differ, every other one randomised."""
    return [DQNMember(Membrane(0.2 + 0.15 * i, 0.3 + 0.1 * i, 0.1 + 0.1 * i, sigma=0.1 * (i % 2)), seed=i)
            for i in range(count)]


def graded_members(count: int) -> list[DQNMember]:
    """`count` spiking members of rising alpha and threshold (beta 0.5, no randomisation)."""
    return [DQNMember(Membrane(0.3 + 0.1 * i, 0.5, 0.1 + 0.05 * i), seed=i) for i in range(count)]


def random_batch(members: int, seed: int, batch: int = 128) -> dict[str, torch.Tensor]:
    """A seeded replay sample per member: CartPole-shaped observations, reward 1, about 10% terminal."""
    g = torch.Generator().manual_seed(seed)
    return {
        "obs": torch.randn(members, batch, 4, generator=g) * 0.5,
        "action": torch.randint(0, 2, (members, batch), generator=g),
        "reward": torch.ones(members, batch),
        "next_obs": torch.randn(members, batch, 4, generator=g) * 0.5,
        "terminated": (torch.rand(members, batch, generator=g) < 0.1).float(),
    }
