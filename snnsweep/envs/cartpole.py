"""Batched CartPole: P independent copies of gymnasium's CartPoleEnv, stepped as one numpy call.

The dynamics are gymnasium's `CartPoleEnv` (euler integrator, float64 state, float32
observations), the episode limits those of its registrations (CartPole-v0: 200 steps, reward
threshold 195; CartPole-v1: 500 / 475). Each member owns a numpy Generator seeded with its seed,
exactly as `env.reset(seed=seed)` seeds gymnasium's, and draws every initial state from it
(uniform(-0.05, 0.05)); so member i replays gymnasium's episodes for `reset(seed=s_i)` followed
by plain `reset()` calls. Finished members are reset automatically inside `step`.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from snnsweep.envs.ids import CARTPOLE_SPECS  # (max episode steps, reward threshold) per version

GRAVITY = 9.8
MASSCART = 1.0
MASSPOLE = 0.1
TOTAL_MASS = MASSPOLE + MASSCART
LENGTH = 0.5  # half the pole's length
POLEMASS_LENGTH = MASSPOLE * LENGTH
FORCE_MAG = 10.0
TAU = 0.02  # seconds between state updates
THETA_THRESHOLD = 12 * 2 * math.pi / 360
X_THRESHOLD = 2.4
RESET_BOUND = 0.05
REWARD = 1.0  # every step, the terminating one included
# the constants in the order the native step (snnsweep/native/cartpole_step.cpp) reads them,
# so the dynamics are written down once
PHYSICS = np.array([GRAVITY, MASSPOLE, TOTAL_MASS, LENGTH, POLEMASS_LENGTH, FORCE_MAG, TAU, X_THRESHOLD,
                    THETA_THRESHOLD], dtype=np.float64)
PHYSICS.setflags(write=False)


@dataclass
class CartPoleStep:
    """Result of one batched step for the stepped members (rows in the order of `members`)."""

    next_obs: np.ndarray  # [M, 4] float32: the observation the action led to (before any auto-reset)
    reward: np.ndarray  # [M] float32
    terminated: np.ndarray  # [M] bool: pole fell or cart left the track
    truncated: np.ndarray  # [M] bool: time limit reached (set even if the step also terminated, as gymnasium's TimeLimit)
    obs: np.ndarray  # [M, 4] float32: the observation to act on next (a fresh initial state where the episode ended)


class BatchedCartPole:
    """P CartPole environments; state [P, 4] float64 as gymnasium keeps it."""

    observation_size = 4
    num_actions = 2

    def __init__(self, seeds: Sequence[int], env_id: str = "CartPole-v0", fixed_start: bool = False) -> None:
        """`fixed_start`: every episode of member i starts where its first did, as the published code's
        `env.reset(seed=seed)` before every episode does (default: each episode draws a new start)."""
        if env_id not in CARTPOLE_SPECS:
            raise ValueError(f"unknown CartPole version {env_id!r}; expected one of {', '.join(CARTPOLE_SPECS)}")
        self.env_id = env_id
        self.max_steps, self.reward_threshold = CARTPOLE_SPECS[env_id]
        self.num_members = len(seeds)
        self.rngs = [np.random.default_rng(int(s)) for s in seeds]  # what gymnasium's reset(seed=s) builds
        self.state = np.zeros((self.num_members, 4), dtype=np.float64)
        self.elapsed = np.zeros(self.num_members, dtype=np.int64)
        self._draw_initial(np.arange(self.num_members))
        self.first_state = self.state.copy() if fixed_start else None

    def _draw_initial(self, rows: np.ndarray) -> None:
        for r in rows:
            self.state[r] = self.rngs[r].uniform(low=-RESET_BOUND, high=RESET_BOUND, size=(4,))
        self.elapsed[rows] = 0

    def reset_members(self, rows: np.ndarray) -> None:
        """Start the next episode of members `rows` (what `step` does where an episode ended)."""
        if self.first_state is None:
            self._draw_initial(rows)
        else:
            self.state[rows] = self.first_state[rows]
            self.elapsed[rows] = 0

    def observations(self, members: np.ndarray | None = None) -> np.ndarray:
        rows = slice(None) if members is None else np.asarray(members)
        return self.state[rows].astype(np.float32)

    def step(self, actions: np.ndarray, members: np.ndarray | None = None) -> CartPoleStep:
        """Apply actions (0 push left, 1 push right) to `members` (all when None); auto-reset finished ones."""
        rows = np.arange(self.num_members) if members is None else np.asarray(members, dtype=np.int64)
        actions = np.asarray(actions)
        if actions.shape != rows.shape:
            raise ValueError(f"expected {rows.size} actions, got shape {actions.shape}")
        state = self.state[rows]  # a copy: updated in place below, then written back
        x, x_dot, theta, theta_dot = state.T
        force = np.where(actions == 1, FORCE_MAG, -FORCE_MAG)
        costheta = np.cos(theta)
        sintheta = np.sin(theta)
        # gymnasium's formulas, term for term, so the float64 results agree with its scalar code
        temp = (force + POLEMASS_LENGTH * np.square(theta_dot) * sintheta) / TOTAL_MASS
        thetaacc = (GRAVITY * sintheta - costheta * temp) / (
            LENGTH * (4.0 / 3.0 - MASSPOLE * np.square(costheta) / TOTAL_MASS)
        )
        xacc = temp - POLEMASS_LENGTH * thetaacc * costheta / TOTAL_MASS
        # the euler step in place, in gymnasium's order (each line reads only values not yet updated);
        # few numpy calls, since at a step of a few members their number is the cost
        x += TAU * x_dot
        x_dot += TAU * xacc
        theta += TAU * theta_dot
        theta_dot += TAU * thetaacc
        self.state[rows] = state
        elapsed = self.elapsed[rows] + 1
        self.elapsed[rows] = elapsed
        # |x| > bound is gymnasium's x < -bound or x > bound (NaN neither)
        terminated = (np.abs(x) > X_THRESHOLD) | (np.abs(theta) > THETA_THRESHOLD)
        truncated = elapsed >= self.max_steps  # gymnasium's TimeLimit
        next_obs = state.astype(np.float32)
        obs = next_obs.copy()
        done = np.flatnonzero(terminated | truncated)
        if done.size:
            self.reset_members(rows[done])
            obs[done] = self.state[rows[done]]
        return CartPoleStep(
            next_obs=next_obs,
            reward=np.full(rows.size, REWARD, dtype=np.float32),
            terminated=terminated,
            truncated=truncated,
            obs=obs,
        )
