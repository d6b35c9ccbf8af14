"""TD3: target arithmetic on constructed transitions, delayed updates, truncation, member independence, learning."""
import numpy as np
import pytest
import torch

from snnsweep.agents import raster
from snnsweep.agents.common import load_state_dict_bytes, state_dict_bytes
from snnsweep.agents.td3 import (
    TABLE2_MEMBRANES,
    TD3Member,
    TD3Population,
    TD3Settings,
    default_membrane,
    load_actor,
    smoothed_target_actions,
    td3_targets,
    train_population,
)
from snnsweep.errors import UserError
from snnsweep.snn import encode
from support.cli import run_cli

SMALL = dict(env="pendulum", hidden=(32, 24), batch_size=16, eval_every=0, eval_episodes=2,
             final_eval_episodes=2, eval_parallel=2)


def small(**kw) -> TD3Settings:
    return TD3Settings(**{**SMALL, **kw})


def test_matmul_dtype_is_auto_by_default_and_a_bad_one_is_named():
    assert TD3Settings().matmul_dtype == "auto"
    with pytest.raises(UserError, match="matmul dtype must be one of float32, bfloat16 or auto, got 'float16'"):
        TD3Settings(matmul_dtype="float16")


def test_defaults_are_the_papers():
    s = TD3Settings()
    assert (s.batch_size, s.gamma, s.tau, s.policy_delay, s.policy_noise, s.noise_clip) == (100, 0.99, 0.005, 2, 0.2, 0.5)
    assert (s.hidden, s.warmup_steps, s.exploration_noise, s.sim_time, s.final_eval_episodes) == ((400, 300), 1000, 0.1, 5, 100)
    assert TABLE2_MEMBRANES["Hopper-v5"] == (0.5, 0.5, 2.0)
    m = default_membrane("ant", "snn-random")
    assert (m.alpha, m.beta, m.threshold, m.sigma) == (0.5, 0.5, 2.5, 0.1)
    assert default_membrane("halfcheetah", "snn-uniform").sigma == 0.0


def test_target_policy_smoothing_is_clipped_per_dimension():
    s = TD3Settings()
    mu = torch.tensor([[[0.0, 1.9, -1.0]]])
    noise = torch.tensor([[[10.0, 10.0, 1.0]]])  # 0.2 * 10 = 2 -> clipped to 0.5 (x max_action 2 = 1.0)
    out = smoothed_target_actions(mu, noise, s, max_action=2.0)
    np.testing.assert_allclose(out.numpy(), [[[1.0, 2.0, -1.0 + 0.2 * 2.0]]], rtol=1e-6)
    out = smoothed_target_actions(mu, -noise, s, max_action=2.0)
    np.testing.assert_allclose(out.numpy(), [[[-1.0, 0.9, -1.4]]], rtol=1e-6)


def test_targets_use_min_of_twins_and_bootstrap_through_truncation():
    reward = torch.tensor([1.0, 1.0, 1.0])
    terminated = torch.tensor([0.0, 1.0, 0.0])  # the third is a time-limit truncation: stored as not terminated
    q1 = torch.tensor([5.0, 5.0, -2.0])
    q2 = torch.tensor([3.0, 7.0, 4.0])
    y = td3_targets(reward, terminated, q1, q2, gamma=0.5)
    np.testing.assert_allclose(y.numpy(), [1 + 0.5 * 3, 1.0, 1 - 0.5 * 2])


def test_replay_stores_truncation_as_not_terminal_with_final_observation():
    pop = TD3Population(small(steps=300, warmup_steps=300), [TD3Member("snn-uniform", None, 4)])
    for _ in range(201):
        pop.step()
    rb = pop.replay
    assert rb.size[0] == 201 and pop.critic_updates == 0
    assert rb.terminated[0, :201].sum() == 0
    # within an episode next_obs[t] == obs[t+1]; across the time limit it is the final state, not the reset one
    torch.testing.assert_close(rb.next_obs[0, :199], rb.obs[0, 1:200])
    assert not torch.allclose(rb.next_obs[0, 199], rb.obs[0, 200])
    assert len(pop.episode_returns[0]) == 1
    pop.close()


def params(module):
    return [p.detach().clone() for p in module.parameters()]


def test_actor_and_targets_update_every_second_critic_update():
    pop = TD3Population(small(steps=200, warmup_steps=100), [TD3Member("ann", None, 0), TD3Member("snn-random", None, 1)])
    for _ in range(100):
        pop.step()
    actor0, critic0 = params(pop.actor), params(pop.critics)
    ta0, tc0 = params(pop.actor_target), params(pop.critics_target)
    pop.step()  # critic update 1: critics move, actor and targets do not
    assert pop.critic_updates == 1
    assert all(not torch.equal(a, b) for a, b in zip(critic0, params(pop.critics)))
    assert all(torch.equal(a, b) for a, b in zip(actor0, params(pop.actor)))
    assert all(torch.equal(a, b) for a, b in zip(ta0 + tc0, params(pop.actor_target) + params(pop.critics_target)))
    pop.step()  # critic update 2: actor moves, targets <- tau * online + (1 - tau) * target
    assert all(not torch.equal(a, b) for a, b in zip(actor0, params(pop.actor)))
    tau = pop.settings.tau
    for old, online, new in zip(ta0 + tc0, params(pop.actor) + params(pop.critics),
                                params(pop.actor_target) + params(pop.critics_target)):
        torch.testing.assert_close(new, (1 - tau) * old + tau * online, rtol=1e-6, atol=1e-7)
    pop.close()


def run_history(settings, members, steps):
    pop = TD3Population(settings, members)
    critic, actor = [], []
    for _ in range(steps):
        pop.step()
        critic.append(pop.last_critic_loss.clone())
        actor.append(pop.last_actor_loss.clone())
    return pop, torch.stack(critic), torch.stack(actor)


@pytest.mark.parametrize("variant", ["snn-random", "ann"])
def test_member_alone_equals_member_in_population(variant):
    s = small(steps=200, warmup_steps=60)
    me = TD3Member(variant, None, 3)
    others = [TD3Member("ann", None, 1), me, TD3Member("snn-uniform", None, 5), TD3Member("snn-random", None, 8)]
    solo, c1, a1 = run_history(s, [me], 70)
    pop, c4, a4 = run_history(s, others, 70)
    torch.testing.assert_close(c1[60:, 0], c4[60:, 1], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(a1[61::2, 0], a4[61::2, 1], rtol=1e-5, atol=1e-5)
    s1, s4 = solo.actor_checkpoint(0), pop.actor_checkpoint(1)
    for k in s1:
        torch.testing.assert_close(s1[k], s4[k], rtol=1e-5, atol=1e-5)
    solo.close()
    pop.close()


def test_perturbing_one_member_leaves_others_gradients_unchanged():
    s = small(steps=200, warmup_steps=50, matmul_dtype="float32")  # the masters take the gradients
    pop = TD3Population(s, [TD3Member("snn-uniform", None, 0), TD3Member("snn-random", None, 1), TD3Member("ann", None, 2)])
    for _ in range(50):
        pop.step()
    batch = pop.replay.sample(s.batch_size)
    noise = pop.smoothing_noise()

    def grads():
        pop.critics.zero_grad(set_to_none=True)
        pop.actor.zero_grad(set_to_none=True)
        (pop.critic_loss(batch, noise).sum() + pop.actor_loss(batch["obs"]).sum()).backward()
        return [p.grad.clone() for p in pop.critics.parameters()], [p.grad.clone() for p in pop.actor.snn.parameters()]

    c_before, a_before = grads()
    with torch.no_grad():  # perturb member 1: its critics (rows 1 and P + 1) and its spiking actor (row 1)
        for p in pop.critics.parameters():
            p[[1, 4]] += torch.randn_like(p[[1, 4]])
        for p in pop.actor.snn.parameters():
            p[1] += torch.randn_like(p[1])
    c_after, a_after = grads()
    for b, a in zip(c_before, c_after):
        torch.testing.assert_close(b[[0, 2, 3, 5]], a[[0, 2, 3, 5]], rtol=0, atol=0)
        assert not torch.allclose(b[[1, 4]], a[[1, 4]])
    for b, a in zip(a_before, a_after):
        torch.testing.assert_close(b[0], a[0], rtol=0, atol=0)
    pop.close()


def test_diverged_member_fails_others_continue():
    pop = TD3Population(small(steps=200, warmup_steps=40), [TD3Member("snn-uniform", None, 0), TD3Member("ann", None, 1)])
    for _ in range(40):
        pop.step()
    with torch.no_grad():
        pop.critics.weights[0][1] = float("nan")  # member 1's first critic
    pop.critics_w.refresh()  # bf16 copies follow their masters, as after every optimiser step
    for _ in range(5):
        pop.step()
    assert pop.active.tolist() == [True, False]
    assert "non-finite" in pop.errors[1]
    assert np.isfinite(float(pop.last_critic_loss[0])) and pop.replay.size.tolist() == [45, 41]
    pop.close()


def test_replay_that_does_not_fit_is_refused():
    with pytest.raises(UserError, match="--replay-size"):
        # 8 members x 1e8 transitions (the largest replay the range table allows): tens of GB
        TD3Population(small(steps=10**8, replay_size=10**8), [TD3Member("ann", None, s) for s in range(8)])


def test_bad_variant_is_a_user_error():
    with pytest.raises(UserError, match="unknown variant"):
        TD3Member("lstm", None, 0)


def test_checkpoint_loads_into_a_single_network():
    s = small(steps=60, warmup_steps=30)
    pop = TD3Population(s, [TD3Member("ann", None, 0), TD3Member("snn-random", None, 1)])
    for _ in range(60):
        pop.step()
    obs = torch.randn(2, 7, 3)
    expected, _ = pop.actor(obs, pop.normaliser.max_abs)
    for p, variant in enumerate(["ann", "snn-random"]):
        state = load_state_dict_bytes(state_dict_bytes(pop.actor_checkpoint(p)))
        net, obs_max = load_actor(state, s, variant)
        torch.testing.assert_close(obs_max, pop.normaliser.max_abs[p : p + 1])
        x = obs[p : p + 1]
        if variant == "ann":
            got = net(x) * pop.max_action
        else:
            got = torch.tanh(net(encode(x / obs_max.unsqueeze(1), s.encoding))[0]) * pop.max_action
        torch.testing.assert_close(got, expected[p : p + 1])
    pop.close()


def test_raster_roundtrip():
    """The one encoder and decoder (agents/raster.py, which the trainer and the dashboards use):
    exact values back, widths that are not a multiple of 8 (bit packing), every layer, and T."""
    rng = np.random.default_rng(0)
    layers = [rng.random((13, 4, 37)) < 0.2, rng.random((13, 4, 5)) < 0.5, np.zeros((13, 4, 8), bool)]
    back, sim_time = raster.decode(raster.encode(layers, 5))
    assert sim_time == 5 and len(back) == len(layers)
    for a, b in zip(layers, back, strict=True):
        assert b.dtype == bool and b.shape == a.shape
        np.testing.assert_array_equal(a, b)


def test_raster_file_as_the_dashboards_draw_it(tmp_path):
    """One env step, T = 3 (two updates), three neurons: known spikes come back, step 0 zero-filled."""
    spikes = np.array([[[1, 0, 1], [0, 1, 1]]], bool)  # [env steps 1, updates 2, neurons 3]
    path = tmp_path / "raster.npz"
    path.write_bytes(raster.encode([spikes], 3))
    layers, sim_time = raster.decode(path)
    assert sim_time == 3
    (steps,) = raster.per_simulation_step(layers, sim_time)
    np.testing.assert_array_equal(steps, [[0, 0, 0], [1, 0, 1], [0, 1, 1]])
    assert steps.mean() == 4 / 9  # spikes per neuron per simulation step, the trainer's firing rate
    from snnsweep.dashboards.td3 import load_raster

    drawn, t = load_raster(path)
    assert t == 3 and len(drawn) == 1
    np.testing.assert_array_equal(drawn[0], steps)
    with pytest.raises(ValueError, match="expected"):
        raster.encode([spikes[0]], 3)  # a 2-D layer has no env-step axis


def test_raster_artifact_is_the_first_final_evaluation_episode():
    """The stored raster is the final evaluation's episode 0, and with one episode its firing rate is
    exactly the member's reported rate (same spikes; the raster holds T-1 updates, the rate divides by T)."""
    s = small(steps=120, warmup_steps=100, final_eval_episodes=1, eval_parallel=1)
    (snn,) = train_population(s, [TD3Member("snn-uniform", None, 0)])
    layers, sim_time = raster.decode(snn.artifacts["raster.npz"])
    assert sim_time == s.sim_time and [a.shape for a in layers] == [(200, 4, 32), (200, 4, 24)]
    rates = [float(a.mean()) for a in raster.per_simulation_step(layers, sim_time)]
    assert rates == pytest.approx(snn.firing_rates, rel=1e-9) and all(r > 0 for r in rates)
    pop = TD3Population(s, [TD3Member("snn-uniform", None, 0)])
    one, three = pop.evaluate(1, raster=True), pop.evaluate(3, raster=True)
    for a, b in zip(one["rasters"][0], three["rasters"][0], strict=True):  # episode 0 also when evaluating more
        np.testing.assert_array_equal(a, b)
    pop.close()


def test_train_population_results_and_firing_rates():
    s = small(steps=120, warmup_steps=100, eval_every=60, final_eval_episodes=3, eval_parallel=2)
    res = train_population(s, [TD3Member("ann", None, 0), TD3Member("snn-uniform", None, 0)], progress=lambda d, t: None)
    ann, snn = res
    assert ann.status == snn.status == "completed"
    assert ann.firing_rates == [] and len(snn.firing_rates) == 2 and all(0 < r < 1 for r in snn.firing_rates)
    assert len(snn.extra["final_eval_returns"]) == 3
    assert snn.metric == pytest.approx(np.mean(snn.extra["final_eval_returns"]))
    assert [step for step, _ in snn.extra["eval_curve"]] == [60]
    layers, sim_time = raster.decode(snn.artifacts["raster.npz"])
    assert sim_time == 5 and [a.shape for a in layers] == [(200, 4, 32), (200, 4, 24)]
    # the raster is episode 0 of the 3 (test_raster_artifact_is_the_first_final_evaluation_episode checks
    # its rate exactly); Pendulum episodes all last 200 steps, so the reported rate is the mean of the 3
    # episodes' rates: episode 0's rate is above 0 and at most 3 times it (measured: 1.4x and 1.7x)
    for layer, rate in zip(raster.per_simulation_step(layers, sim_time), snn.firing_rates, strict=True):
        assert 0 < layer.mean() <= 3 * rate
    assert "raster.npz" not in ann.artifacts and len(snn.episode_returns) == 0


@pytest.mark.slow
def test_pendulum_learning_ann_and_spiking_actor():
    """Both actors improve clearly on Pendulum-v1 within 6,000 env steps (by > 500 and to > -800).

    Hidden 64/64 instead of the paper's 400/300 to fit CI time on 2 shared cores (400/300 runs
    at ~30 env-steps/s there); everything else is the paper's TD3 setup.
    """
    s = TD3Settings(env="pendulum", steps=6000, hidden=(64, 64), eval_every=0, final_eval_episodes=10, eval_parallel=10)
    members = [TD3Member("ann", None, 0), TD3Member("snn-uniform", None, 0)]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # small matmuls: a second OpenMP thread only adds contention on 2 shared cores
    try:
        before = TD3Population(s, members)
        initial = before.evaluate(10)["returns"].mean(axis=1)
        before.close()
        res = train_population(s, members)
    finally:
        torch.set_num_threads(threads)
    for r, init in zip(res, initial):
        assert r.status == "completed"
        assert init < -1000 and r.metric > init + 500 and r.metric > -800, (init, r.metric)


def test_cli_registers_every_gym_env():
    from snnsweep.cli import TD3_ENVS
    from snnsweep.envs import GYM_ENVS

    assert TD3_ENVS == tuple(GYM_ENVS)


def snnsweep_cli(*args, cwd):
    import os

    env = {**os.environ, "OMP_NUM_THREADS": "1"}  # small matmuls on 2 shared cores
    return run_cli(*args, cwd=cwd, timeout=300, env=env)


def test_cli_bad_input_is_one_line_and_writes_nothing(tmp_path):
    r = snnsweep_cli("train", "hopper", "--variants", "ann,lstm", "--out", str(tmp_path / "run"), cwd=tmp_path)
    assert r.returncode == 2 and "unknown variant" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    from snnsweep.agents.td3.run import run_training

    common = dict(env="hopper", variants="ann,snn-uniform", seeds=5, steps=1000, timing="reference", sim_time=5,
                  alpha=None, beta=None, threshold=None, replay_size=1000, eval_every=0, bf16=False,
                  out=tmp_path / "run", command="test")
    for change, message in (({"steps": 10**8, "replay_size": 10**8}, "--replay-size"),
                            ({"threshold": -1.0}, "threshold"), ({"timing": "loihi"}, "--timing"),
                            ({"seeds": 0}, "--seeds")):
        with pytest.raises(UserError, match=message):
            run_training(**{**common, **change})
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
def test_cli_train_pendulum_writes_run_folder(tmp_path):
    import json

    r = snnsweep_cli("train", "pendulum", "--variants", "ann,snn-random", "--seeds", "1", "--steps", "120",
                     "--eval-every", "0", "--final-eval-episodes", "4", "--out", str(tmp_path / "run"), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "completed" in r.stdout and "run written to" in r.stdout
    doc = json.loads((tmp_path / "run" / "results.json").read_text())
    ann, snn = doc["members"]
    assert (ann["variant"], snn["variant"]) == ("ann", "snn-random")
    assert len(snn["extra"]["final_eval_returns"]) == 4 and snn["membrane"]["sigma"] == 0.1
    assert (tmp_path / "run" / snn["artifacts"]["raster.npz"]).exists()
    state = torch.load(tmp_path / "run" / snn["checkpoint"], weights_only=True)
    assert state["obs_max"].shape == (1, 3) and state["weights.0"].shape == (1, 6, 400)
