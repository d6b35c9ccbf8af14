"""Closed-loop episodes for scoring: P members x N seeds stepped together, finished ones dropping out.

A rollout hands the policy one [P, W, obs] batch per step: member m's live episodes packed into
its first rows, in seed order, so a member sees exactly the rows a lone run of it would see (the
scorer relies on that for bit-identical batched scores). CartPole runs on `BatchedCartPole` (the
training environment: gymnasium's dynamics as one numpy call, tested equal to gymnasium step by
step); every other environment is one gymnasium env per member and seed.
"""
from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence

import gymnasium as gym
import numpy as np
import torch

from snnsweep.envs.cartpole import CARTPOLE_SPECS, BatchedCartPole
from snnsweep.errors import UserError

Policy = Callable[[torch.Tensor, Sequence[int]], torch.Tensor]  # ([P, W, in], live rows per member) -> [P, W, out]
ActionRule = Callable[[torch.Tensor, Sequence[int]], list]  # readouts -> per member, actions of its live rows
Observer = Callable[[torch.Tensor, torch.Tensor, Sequence[int]], None]


def make_env(env_id: str) -> gym.Env:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # CartPole-v0 (the paper's) is "out of date"
        try:
            return gym.make(env_id)
        except gym.error.Error as exc:
            raise UserError(f"cannot make environment {env_id!r}: {exc}") from None


class GymEpisodes:
    """One gymnasium env per (member, seed), flat index member * N + episode; reused across rollouts."""

    def __init__(self, env_id: str, members: int, seeds: Sequence[int]) -> None:
        self.seeds = [int(s) for s in seeds] * members
        self.envs: list[gym.Env] = []
        try:
            self.envs.extend(make_env(env_id) for _ in self.seeds)
        except BaseException:
            self.close()
            raise

    def reset(self) -> np.ndarray:
        return np.stack([np.asarray(env.reset(seed=s)[0], dtype=np.float32).reshape(-1)
                         for env, s in zip(self.envs, self.seeds)])

    def step(self, index: np.ndarray, actions: Sequence) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        obs, rewards, done = [], np.zeros(len(index)), np.zeros(len(index), dtype=bool)
        for k, (i, a) in enumerate(zip(index, actions)):
            o, reward, terminated, truncated, _ = self.envs[i].step(a)
            obs.append(np.asarray(o, dtype=np.float32).reshape(-1))
            rewards[k], done[k] = float(reward), terminated or truncated
        return np.stack(obs), rewards, done

    def close(self) -> None:
        for env in self.envs:
            env.close()


class CartPoleEpisodes:
    """CartPole-v0/v1 for every (member, seed) as one BatchedCartPole, rebuilt (re-seeded) per rollout."""

    def __init__(self, env_id: str, members: int, seeds: Sequence[int]) -> None:
        self.env_id, self.seeds = env_id, [int(s) for s in seeds] * members
        self.env: BatchedCartPole | None = None

    def reset(self) -> np.ndarray:
        self.env = BatchedCartPole(self.seeds, self.env_id)  # member i: gymnasium's reset(seed=seeds[i])
        return self.env.observations()

    def step(self, index: np.ndarray, actions: Sequence) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        out = self.env.step(np.asarray(actions), members=index)  # finished members auto-reset: never stepped again
        return out.next_obs, out.reward.astype(np.float64), out.terminated | out.truncated

    def close(self) -> None:
        self.env = None


def episodes_for(env_id: str, members: int, seeds: Sequence[int]) -> GymEpisodes | CartPoleEpisodes:
    return (CartPoleEpisodes if env_id in CARTPOLE_SPECS else GymEpisodes)(env_id, members, seeds)


def rollout(
    episodes: GymEpisodes | CartPoleEpisodes,
    members: int,
    policy: Policy,
    preprocess: Callable[[torch.Tensor], torch.Tensor],
    actions: ActionRule,
    observe: Observer | None = None,
) -> np.ndarray:
    """Returns [members, N]: the return of every member's episode on every seed."""
    n = len(episodes.seeds) // members
    obs = episodes.reset()
    returns = np.zeros(members * n)
    live = [list(range(m * n, (m + 1) * n)) for m in range(members)]  # flat indices, in seed order
    while any(live):
        rows = [len(ep) for ep in live]
        index = np.fromiter((i for ep in live for i in ep), dtype=np.int64)
        member = np.repeat(np.arange(members), rows)
        slot = np.concatenate([np.arange(r) for r in rows])
        batch = np.zeros((members, max(rows), obs.shape[1]), dtype=np.float32)
        batch[member, slot] = obs[index]
        x = preprocess(torch.from_numpy(batch))
        out = policy(x, rows)
        if observe is not None:
            observe(x, out, rows)
        chosen = actions(out, rows)
        acts = [a for m, r in enumerate(rows) for a in chosen[m][:r]]
        next_obs, rewards, done = episodes.step(index, acts)
        obs[index] = next_obs
        returns[index] += rewards
        ended = set(index[done].tolist())
        live = [[i for i in ep if i not in ended] for ep in live]
    return returns.reshape(members, n)
