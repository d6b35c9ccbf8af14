"""P gymnasium / MuJoCo environments stepped together, and the spiking actor's observation normaliser.

`GymPopulation` owns one environment instance per member: each is seeded once, on its own, at
its first reset (later resets continue that member's stream, so episodes differ), observations
come back as one [P, obs_dim] array, and a member whose episode ends is reset automatically.
`step` returns the true next observation (for the replay buffer: a time-limit truncation is
bootstrapped through, so the final observation is needed) and, separately, the observation to
act on next (the reset one where an episode ended).

`GymPopulation.state` / `load_state` capture and restore every member's environment mid-episode
(for snapshots): the simulator's integration state, every wrapper's counters (TimeLimit's elapsed
steps), the environment's random generator, and the episode returns so far.

`ObsNormaliser` is the paper's actor input: observations divided by the running maximum of
|obs| per dimension, one running maximum per member.

The paper used the -v3 MuJoCo ids (Hopper-v3, ...); gymnasium 1.x with the `mujoco` bindings
only ships -v5 (v3 needs the retired mujoco-py), so we use Pendulum-v1, Hopper-v5,
HalfCheetah-v5 and Ant-v5.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch

from snnsweep.envs.ids import GYM_ENVS, resolve_env_id  # noqa: F401  (re-exported)
from snnsweep.errors import UserError


@dataclass
class PopulationStep:
    """Result of stepping every member once; arrays have the member axis first."""

    next_obs: np.ndarray  # [P, obs_dim] true next observation (final one where an episode ended)
    reward: np.ndarray  # [P]
    terminated: np.ndarray  # [P] bool: a terminal state (no bootstrap)
    truncated: np.ndarray  # [P] bool: time limit (bootstrap through it)
    obs: np.ndarray  # [P, obs_dim] observation to act on next (reset observation where done)
    finished_returns: list[tuple[int, float, int]]  # (member, return, length) of episodes that ended


class GymPopulation:
    """P independent instances of one gymnasium environment, seeded per member, auto-reset."""

    def __init__(self, env_id: str, seeds: Sequence[int]) -> None:
        self.env_id = resolve_env_id(env_id)
        self.envs = [gym.make(self.env_id) for _ in seeds]
        self.seeds = [int(s) for s in seeds]
        space = self.envs[0].action_space
        if not isinstance(space, gym.spaces.Box):
            raise UserError(f"{self.env_id} has a discrete action space; TD3 needs continuous actions")
        if not np.allclose(space.low, -space.high):
            raise ValueError(f"{self.env_id}: asymmetric action bounds are not supported")
        self.obs_dim = int(np.prod(self.envs[0].observation_space.shape))
        self.act_dim = int(np.prod(space.shape))
        self.max_action = float(space.high[0])
        self.obs_high = np.asarray(self.envs[0].observation_space.high, dtype=np.float64).reshape(-1)
        self.max_episode_steps = self.envs[0].spec.max_episode_steps if self.envs[0].spec else None
        self.returns = np.zeros(len(seeds))
        self.lengths = np.zeros(len(seeds), dtype=np.int64)
        self.obs: np.ndarray | None = None

    @property
    def num_members(self) -> int:
        return len(self.envs)

    def reset(self) -> np.ndarray:
        """First reset: each member seeded once with its own seed."""
        self.obs = np.stack([env.reset(seed=s)[0] for env, s in zip(self.envs, self.seeds)]).astype(np.float32)
        self.returns[:] = 0.0
        self.lengths[:] = 0
        return self.obs

    def step(self, actions: np.ndarray, members: Sequence[int] | None = None) -> PopulationStep:
        """Step the members in `members` (all when None) with actions [len(members), act_dim]."""
        if self.obs is None:
            raise RuntimeError("reset() before step()")
        rows = range(self.num_members) if members is None else members
        next_obs, obs = [], []
        rewards, terms, truncs = [], [], []
        finished = []
        for a, m in zip(actions, rows):
            o, r, term, trunc, _ = self.envs[m].step(a)
            o = np.asarray(o, dtype=np.float32)
            self.returns[m] += r
            self.lengths[m] += 1
            next_obs.append(o)
            rewards.append(r)
            terms.append(term)
            truncs.append(trunc)
            if term or trunc:
                finished.append((m, float(self.returns[m]), int(self.lengths[m])))
                self.returns[m] = 0.0
                self.lengths[m] = 0
                o = np.asarray(self.envs[m].reset()[0], dtype=np.float32)  # continues the member's stream
            self.obs[m] = o
            obs.append(o)
        return PopulationStep(
            next_obs=np.stack(next_obs),
            reward=np.asarray(rewards, dtype=np.float32),
            terminated=np.asarray(terms, dtype=bool),
            truncated=np.asarray(truncs, dtype=bool),
            obs=np.stack(obs),
            finished_returns=finished,
        )

    def state(self) -> dict:
        """Everything `load_state` needs to continue every member's episode exactly where it is."""
        return {"envs": [env_state(env) for env in self.envs], "returns": self.returns.copy(),
                "lengths": self.lengths.copy(), "obs": None if self.obs is None else self.obs.copy()}

    def load_state(self, state: dict) -> None:
        """Put back what `state` captured; the environments must be of the same id, reset once."""
        if len(state["envs"]) != self.num_members:
            raise ValueError(f"{len(state['envs'])} environments in the state, {self.num_members} here")
        for env, saved in zip(self.envs, state["envs"], strict=True):
            load_env_state(env, saved)
        self.returns[:] = state["returns"]
        self.lengths[:] = state["lengths"]
        self.obs = None if state["obs"] is None else np.array(state["obs"], dtype=np.float32)

    def close(self) -> None:
        for env in self.envs:
            env.close()


_PLAIN = (bool, int, float, str, type(None), np.generic)


def _layers(env: gym.Env) -> list:
    """The wrappers from the outside in, then the environment itself."""
    layers = [env]
    while isinstance(layers[-1], gym.Wrapper):
        layers.append(layers[-1].env)
    return layers


def env_state(env: gym.Env) -> dict:
    """One environment's state mid-episode: per layer (wrappers, then the environment) its plain attributes
    (numbers, arrays: TimeLimit's elapsed steps, Pendulum's state, ...) and random generators; for MuJoCo
    the integration state (mj_getState with mjSTATE_INTEGRATION: positions, velocities, actuator state,
    controls and the solver's warm start), so that stepping on gives the same floats as never stopping."""
    layers = []
    for layer in _layers(env):
        attrs: dict = {}
        for name, value in vars(layer).items():
            if isinstance(value, _PLAIN) or (isinstance(value, np.ndarray) and value.dtype != object):
                attrs[name] = value.copy() if isinstance(value, np.ndarray) else value
            elif isinstance(value, np.random.Generator):
                attrs[name] = {"generator": value.bit_generator.state}
        layers.append(attrs)
    out: dict = {"layers": layers}
    physics = _mujoco_of(env)
    if physics is not None:
        mujoco, model, data = physics
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        buf = np.empty(mujoco.mj_stateSize(model, spec))
        mujoco.mj_getState(model, data, buf, spec)
        out["mujoco"] = buf
    return out


def load_env_state(env: gym.Env, state: dict) -> None:
    """Put back what `env_state` captured (into an environment of the same id)."""
    layers = _layers(env)
    if len(layers) != len(state["layers"]):
        raise ValueError(f"the state has {len(state['layers'])} wrapper layers, the environment {len(layers)}")
    for layer, attrs in zip(layers, state["layers"], strict=True):
        for name, value in attrs.items():
            current = getattr(layer, name, None)
            if isinstance(value, dict):  # a random generator
                gen = current if isinstance(current, np.random.Generator) else np.random.Generator(
                    getattr(np.random, value["generator"]["bit_generator"])())
                gen.bit_generator.state = value["generator"]
                setattr(layer, name, gen)
            elif isinstance(value, np.ndarray) and isinstance(current, np.ndarray) and current.shape == value.shape \
                    and current.dtype == value.dtype:
                current[...] = value  # in place: other objects may hold views of it
            else:
                setattr(layer, name, value.copy() if isinstance(value, np.ndarray) else value)
    physics = _mujoco_of(env)
    if ("mujoco" in state) != (physics is not None):
        raise ValueError("the state and the environment disagree on whether it is a MuJoCo environment")
    if physics is not None:
        mujoco, model, data = physics
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        buf = np.ascontiguousarray(state["mujoco"], dtype=np.float64)
        if buf.size != mujoco.mj_stateSize(model, spec):
            raise ValueError("the saved MuJoCo state has another size than this model's")
        mujoco.mj_setState(model, data, buf, spec)


def _mujoco_of(env: gym.Env) -> tuple | None:
    """(mujoco, model, data) of a MuJoCo environment, else None (mujoco is imported only where one is used)."""
    base = env.unwrapped
    data = getattr(base, "data", None)
    if data is None or type(data).__module__.split(".")[0] != "mujoco":
        return None
    import mujoco

    return mujoco, base.model, data


def make_gym_population(env: str, seeds: Sequence[int]) -> GymPopulation:
    """Factory used by the agents and the CLI: `env` is a short name or a gymnasium id."""
    return GymPopulation(env, seeds)


class ObsNormaliser:
    """Running maximum of |obs| per dimension per member; obs / max is the spiking actor's input.

    Initialised as the published code does: the observation space's bound where it is finite,
    1 where it is infinite; then max(max, |obs|) for every observation seen in training.
    """

    def __init__(self, num_members: int, obs_high: np.ndarray, device: torch.device | str | None = None) -> None:
        high = np.where(np.isfinite(obs_high), np.abs(obs_high), 1.0)
        high = np.where(high > 0, high, 1.0)
        self.max_abs = torch.as_tensor(np.tile(high, (num_members, 1)), dtype=torch.float32, device=device)

    def update(self, obs: torch.Tensor, members: torch.Tensor | None = None) -> None:
        """obs [M, obs_dim] for the members `members` (all when None)."""
        if members is None:
            self.max_abs = torch.maximum(self.max_abs, obs.abs())
        else:
            self.max_abs[members] = torch.maximum(self.max_abs[members], obs.abs())

    def __call__(self, obs: torch.Tensor, members: torch.Tensor | None = None) -> torch.Tensor:
        """obs [M, B, obs_dim] -> obs / max |obs| of each member."""
        scale = self.max_abs if members is None else self.max_abs[members]
        return obs / scale.unsqueeze(1)
