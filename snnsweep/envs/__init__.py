"""Environment factories: batched CartPole (cartpole.py); gymnasium/MuJoCo populations (gym_population.py)."""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from snnsweep.envs.cartpole import BatchedCartPole
from snnsweep.envs.ids import CARTPOLE_SPECS, GYM_ENVS


def __getattr__(name: str) -> Any:
    """GymPopulation and make_gym_population load gymnasium and torch on first use, not on import."""
    if name in ("GymPopulation", "make_gym_population"):
        from snnsweep.envs import gym_population

        return getattr(gym_population, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def make_cartpole(env_id: str, seeds: Sequence[int], fixed_start: bool = False) -> BatchedCartPole:
    """One CartPole per seed, stepped together (`fixed_start`: every episode from the member's first start)."""
    return BatchedCartPole(seeds, env_id, fixed_start)


__all__ = ["CARTPOLE_SPECS", "GYM_ENVS", "BatchedCartPole", "GymPopulation", "make_cartpole", "make_gym_population"]
