"""Batched CartPole against gymnasium's CartPoleEnv, stepped side by side with the same actions."""
from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

from snnsweep.envs import make_cartpole


def balancing_actions(obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A decent controller with random flips, so episodes both fall and reach the time limit."""
    push_right = (obs[:, 2] + 0.5 * obs[:, 3] + 0.01 * obs[:, 1]) > 0
    flip = rng.random(len(obs)) < np.linspace(0.02, 0.4, len(obs))  # from nearly perfect to clumsy
    return (push_right ^ flip).astype(np.int64)


@pytest.mark.parametrize("env_id,limit", [("CartPole-v0", 200), ("CartPole-v1", 500)])
def test_matches_gymnasium_step_by_step(env_id, limit):
    seeds = [0, 7, 12345]
    batched = make_cartpole(env_id, seeds)
    assert batched.max_steps == limit
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # CartPole-v0 is "out of date" for gymnasium
        refs = [gym.make(env_id) for _ in seeds]
    obs = np.stack([env.reset(seed=s)[0] for env, s in zip(refs, seeds)])
    np.testing.assert_array_equal(batched.observations(), obs)
    rng = np.random.default_rng(0)
    terminations = truncations = 0
    for _ in range(2500):
        actions = balancing_actions(obs, rng)
        out = batched.step(actions)
        for i, env in enumerate(refs):
            o, r, term, trunc, _ = env.step(int(actions[i]))
            np.testing.assert_array_equal(out.next_obs[i], o)
            if not (term or trunc):  # the float64 state itself, not only its float32 observation
                np.testing.assert_array_equal(batched.state[i], env.unwrapped.state)
            assert (out.reward[i], out.terminated[i], out.truncated[i]) == (r, term, trunc)
            if term or trunc:
                terminations += term
                truncations += trunc
                o, _ = env.reset()  # gymnasium's stream goes on from the seed: so must the member's
            obs[i] = o
        np.testing.assert_array_equal(out.obs, obs)
    assert terminations > 5 and truncations >= 2  # both ways an episode ends were exercised


def test_steps_only_the_given_members():
    env = make_cartpole("CartPole-v0", [1, 2, 3])
    before = env.state.copy()
    out = env.step(np.array([1, 0]), members=np.array([2, 0]))
    assert out.next_obs.shape == (2, 4)
    np.testing.assert_array_equal(env.state[1], before[1])
    assert env.elapsed.tolist() == [1, 0, 1]
    with pytest.raises(ValueError, match="expected 2 actions"):
        env.step(np.array([1]), members=np.array([2, 0]))


def test_members_are_seeded_on_their_own():
    a = make_cartpole("CartPole-v0", [5, 6]).observations()
    b = make_cartpole("CartPole-v0", [6]).observations()
    np.testing.assert_array_equal(a[1], b[0])
    assert not np.array_equal(a[0], a[1])
    assert np.all(np.abs(a) <= 0.05)
    with pytest.raises(ValueError, match="unknown CartPole version"):
        make_cartpole("CartPole-v9", [0])


def test_fixed_start_begins_every_episode_where_the_published_reset_does():
    """fixed_start: every episode of a member starts from gymnasium's reset(seed=seed) state, as the
    published code's reset(seed=...) before every episode gives; by default each episode draws anew."""
    seeds = [0, 7]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        published = np.stack([gym.make("CartPole-v0").reset(seed=s)[0] for s in seeds])
    fixed, fresh = make_cartpole("CartPole-v0", seeds, fixed_start=True), make_cartpole("CartPole-v0", seeds)
    starts: dict[str, list[np.ndarray]] = {"fixed": [], "fresh": []}
    for name, env in (("fixed", fixed), ("fresh", fresh)):
        np.testing.assert_array_equal(env.observations(), published)
        for _ in range(300):  # always pushing right: every episode falls within a few dozen steps
            out = env.step(np.ones(2, dtype=np.int64))
            ended = out.terminated | out.truncated
            starts[name].extend(out.obs[ended])
    assert len(starts["fixed"]) >= 10 and len(starts["fresh"]) >= 10
    assert all(any(np.array_equal(s, p) for p in published) for s in starts["fixed"])
    assert not any(any(np.array_equal(s, p) for p in published) for s in starts["fresh"])
