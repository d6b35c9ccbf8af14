"""GymPopulation (P real gymnasium/MuJoCo environments stepped together) and the observation normaliser."""
import numpy as np
import pytest
import torch

from snnsweep.envs.gym_population import GymPopulation, ObsNormaliser, make_gym_population, resolve_env_id
from snnsweep.errors import UserError


def test_member_seeded_on_its_own():
    """Member with seed 7 sees the same observations alone and beside another member."""
    alone = GymPopulation("pendulum", [7])
    pair = GymPopulation("Pendulum-v1", [3, 7])
    np.testing.assert_array_equal(alone.reset()[0], pair.reset()[1])
    assert not np.allclose(pair.obs[0], pair.obs[1])
    rng = np.random.default_rng(0)
    for _ in range(450):  # crosses two episode boundaries: resets continue the member's own stream
        a = rng.uniform(-2, 2, (2, 1)).astype(np.float32)
        s_alone = alone.step(a[1:])
        s_pair = pair.step(a)
        np.testing.assert_array_equal(s_alone.obs[0], s_pair.obs[1])
        np.testing.assert_array_equal(s_alone.reward[0], s_pair.reward[1])


def test_episodes_after_the_first_start_elsewhere():
    pop = GymPopulation("pendulum", [0])
    first = pop.reset().copy()
    starts = []
    for _ in range(400):
        out = pop.step(np.zeros((1, 1), np.float32))
        if out.finished_returns:
            starts.append(out.obs[0].copy())
    assert len(starts) == 2
    assert not np.allclose(starts[0], first) and not np.allclose(starts[0], starts[1])


def test_time_limit_is_truncation_with_true_final_observation():
    pop = GymPopulation("pendulum", [1, 2])
    pop.reset()
    total = np.zeros(2)
    for t in range(200):
        out = pop.step(np.full((2, 1), 0.5, np.float32))
        total += out.reward
        if t < 199:
            assert not out.truncated.any() and not out.finished_returns
            np.testing.assert_array_equal(out.next_obs, out.obs)
    assert out.truncated.all() and not out.terminated.any()
    assert not np.allclose(out.next_obs, out.obs)  # next_obs is the final state, obs the reset one
    assert [(m, length) for m, _, length in out.finished_returns] == [(0, 200), (1, 200)]
    np.testing.assert_allclose([r for _, r, _ in out.finished_returns], total, rtol=1e-5)


def test_hopper_falls_terminated_not_truncated():
    pop = make_gym_population("hopper", [0])
    pop.reset()
    for _ in range(1000):
        out = pop.step(np.ones((1, 3), np.float32))
        if out.finished_returns:
            break
    assert out.terminated[0] and not out.truncated[0]
    assert out.finished_returns[0][2] < 1000


def test_step_subset_of_members():
    pop = GymPopulation("pendulum", [0, 1, 2])
    before = pop.reset().copy()
    out = pop.step(np.zeros((1, 1), np.float32), members=[1])
    assert out.next_obs.shape == (1, 3)
    np.testing.assert_array_equal(pop.obs[[0, 2]], before[[0, 2]])
    assert not np.allclose(pop.obs[1], before[1])


def test_normaliser_running_max_per_member():
    norm = ObsNormaliser(2, np.array([1.0, np.inf, 8.0]))
    np.testing.assert_array_equal(norm.max_abs.numpy(), [[1, 1, 8], [1, 1, 8]])
    norm.update(torch.tensor([[-3.0, 0.5, 1.0], [0.0, 2.0, -10.0]]))
    norm.update(torch.tensor([[2.0, -4.0, 0.0]]), torch.tensor([0]))
    np.testing.assert_array_equal(norm.max_abs.numpy(), [[3, 4, 8], [1, 2, 10]])
    x = torch.tensor([[[-3.0, 2.0, 4.0]], [[1.0, -1.0, 5.0]]])
    np.testing.assert_allclose(norm(x).numpy(), [[[-1, 0.5, 0.5]], [[1, -0.5, 0.5]]])


def test_unknown_env_is_a_user_error():
    with pytest.raises(UserError, match="unknown environment"):
        resolve_env_id("walker")


@pytest.mark.parametrize("env_id, before, after", [("Hopper-v5", 120, 300), ("Pendulum-v1", 150, 120)])
def test_environments_restored_mid_episode_step_on_to_the_same_floats(env_id, before, after):
    """Under random actions Hopper falls every few tens of steps, before the snapshot too (its resets draw
    from np_random: without it, or without the MuJoCo state, this fails); Pendulum's 200-step TimeLimit
    ends its episode after the snapshot at 150 (without the elapsed-steps count, this fails)."""
    import io

    from snnsweep.agents.snapshot_file import from_storable, to_storable

    envs = GymPopulation(env_id, [1, 2])
    actions = np.random.default_rng(0).uniform(-1, 1, (before + after, 2, envs.act_dim)).astype(np.float32)
    envs.reset()
    for a in actions[:before]:
        envs.step(a)
    buf = io.BytesIO()
    torch.save(to_storable(envs.state()), buf)
    through = [envs.step(a) for a in actions[before:]]
    restored = GymPopulation(env_id, [1, 2])
    restored.reset()
    restored.load_state(from_storable(torch.load(io.BytesIO(buf.getvalue()), weights_only=True)))
    again = [restored.step(a) for a in actions[before:]]
    assert sum(len(s.finished_returns) for s in through) >= 2  # episodes end (and reset) after the snapshot
    for x, y in zip(through, again, strict=True):
        assert np.array_equal(x.next_obs, y.next_obs) and np.array_equal(x.obs, y.obs)
        assert np.array_equal(x.reward, y.reward) and np.array_equal(x.truncated, y.truncated)
        assert x.finished_returns == y.finished_returns
