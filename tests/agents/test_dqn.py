"""Population DQN: members are independent, finished or diverged members leave cleanly, and it learns."""
from __future__ import annotations

import dataclasses
import hashlib
import json

import numpy as np
import pytest
import torch

from snnsweep.agents.common import load_state_dict_bytes
from snnsweep.agents.dqn import DQNMember, DQNSettings, WorkingSet, build_q_network, td_losses, train_population
from snnsweep.snn import Membrane
from support.cli import run_cli
from support.dqn_inputs import THREE_MEMBERS, random_batch

SHORT = DQNSettings(episodes=12)
# the published configuration's best 100-episode mean over 200 episodes: 34-171 per seed, 108-111 on
# average over seeds 0-47 (two float-level variants of the same arithmetic; such a change reshuffles
# which seeds learn, so the test asks for a population that learns, not for particular seeds)
LEARN_EPISODES = 200
A, *OTHERS = THREE_MEMBERS


def weights_of(work: WorkingSet, position: int) -> list[torch.Tensor]:
    return [p.detach()[position].clone() for p in work.params.values()]


@pytest.mark.parametrize("network", ["snn", "ann"])
def test_member_alone_equals_member_inside_a_population(network):
    settings = dataclasses.replace(SHORT, network=network)
    members = [A] + OTHERS if network == "snn" else [DQNMember(None, 3), DQNMember(None, 11), DQNMember(None, 12)]
    alone = train_population(settings, members[:1])[0]
    inside = train_population(settings, [members[1], members[0], members[2]])
    assert [r.extra["seed"] for r in inside] == [11, 3, 12]  # results come back in member order
    together = inside[1]
    assert alone.extra["updates"] > 20  # the comparison covers many updates, and compaction of the others
    assert together.episode_returns == alone.episode_returns
    assert together.env_steps == alone.env_steps
    a, b = load_state_dict_bytes(alone.checkpoint), load_state_dict_bytes(together.checkpoint)
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(b[key], a[key], rtol=0, atol=1e-5)
    assert together.firing_rates == pytest.approx(alone.firing_rates, abs=1e-9)
    assert inside[0].episode_returns != together.episode_returns  # the neighbours really are different members


def test_losses_and_weights_match_alone_and_gradients_stay_in_their_member():
    settings = DQNSettings()
    population = WorkingSet(build_q_network(settings, OTHERS[:1] + [A] + OTHERS[1:]), settings, torch.device("cpu"))
    solo = WorkingSet(build_q_network(settings, [A]), settings, torch.device("cpu"))
    for k in range(5):
        batch = random_batch(3, seed=k)
        own = {name: t[1:2] for name, t in batch.items()}
        loss_pop = td_losses(population.net, population.online(), {**population.target, **population.buffers},
                                      batch, settings.gamma, settings.encoding)
        loss_solo = td_losses(solo.net, solo.online(), {**solo.target, **solo.buffers}, own, settings.gamma,
                                 settings.encoding)
        torch.testing.assert_close(loss_pop[1:2].detach(), loss_solo.detach(), rtol=0, atol=1e-5)
        population.update(batch)
        solo.update(own)
        for w_pop, w_solo in zip(weights_of(population, 1), weights_of(solo, 0)):
            torch.testing.assert_close(w_pop, w_solo, rtol=0, atol=1e-5)

    # perturbing member 0 (its weights and its data) leaves member 2's gradients exactly unchanged
    def gradients(work: WorkingSet, batch: dict[str, torch.Tensor]) -> list[torch.Tensor]:
        work.optimizer.zero_grad(set_to_none=True)
        td_losses(work.net, work.online(), {**work.target, **work.buffers}, batch, settings.gamma,
                     settings.encoding).sum().backward()
        return [p.grad.clone() for p in work.params.values()]

    batch = random_batch(3, seed=99)
    before = gradients(population, batch)
    with torch.no_grad():
        for p in population.params.values():
            p[0].mul_(-3.0).add_(0.7)
    batch["obs"][0] += 5.0
    batch["reward"][0] = -100.0
    after = gradients(population, batch)
    assert any(not torch.equal(g0[0], g1[0]) for g0, g1 in zip(before, after))
    for g0, g1 in zip(before, after):
        assert torch.equal(g0[2], g1[2])


def test_leaving_members_keep_adam_state_of_the_rest_and_nan_marks_only_its_member():
    settings = DQNSettings()
    members = [A] + OTHERS
    full = WorkingSet(build_q_network(settings, members), settings, torch.device("cpu"))
    kept = WorkingSet(build_q_network(settings, members), settings, torch.device("cpu"))
    for k in range(3):  # build up Adam moments
        full.update(random_batch(3, seed=k))
        kept.update(random_batch(3, seed=k))
    kept.keep(np.array([0, 2]))
    assert kept.rows.tolist() == [0, 2] and next(iter(kept.params.values())).shape[0] == 2
    batch = random_batch(3, seed=50)
    bad = {k: v.clone() for k, v in batch.items()}
    bad["reward"][1] = float("nan")
    healthy = full.update(bad)
    assert healthy.tolist() == [True, False, True]
    kept.update({k: v[[0, 2]] for k, v in batch.items()})
    for position_full, position_kept in ((0, 0), (2, 1)):  # the NaN of member 1 reached no one else
        for w_full, w_kept in zip(weights_of(full, position_full), weights_of(kept, position_kept)):
            torch.testing.assert_close(w_kept, w_full, rtol=0, atol=1e-6)
    assert not torch.isfinite(weights_of(full, 1)[0]).all()


def test_result_fields_and_checkpoint_loads_into_a_single_network():
    (result,) = train_population(dataclasses.replace(SHORT, episodes=3), [A])
    assert result.status == "completed" and len(result.episode_returns) == 3
    assert result.env_steps == sum(result.episode_returns)  # +1 per step
    assert result.metric is None and not result.solved  # fewer episodes than one 100-episode window
    assert len(result.firing_rates) == 2 and all(0 < r < 1 for r in result.firing_rates)
    net = build_q_network(SHORT, [A])
    net.load_state_dict(load_state_dict_bytes(result.checkpoint))  # strict: same keys, same shapes
    assert result.extra["network"] == "snn" and result.extra["population_size"] == 1


def test_bad_settings_are_rejected():
    with pytest.raises(ValueError, match="env_id"):
        DQNSettings(env_id="MountainCar-v0").validate()
    with pytest.raises(ValueError, match="matmul_dtype"):
        DQNSettings(matmul_dtype="float16").validate()
    with pytest.raises(ValueError, match="membrane"):
        train_population(DQNSettings(episodes=1), [DQNMember(None, 0)])


@pytest.mark.slow
def test_published_configuration_learns_as_one_population():
    """One-neuron, T = 3, alpha = beta = 0.5, threshold 0.2 (the published notebook), 4 seeds together."""
    members = [DQNMember(Membrane(0.5, 0.5, 0.2), seed=s) for s in range(4)]
    results = train_population(DQNSettings(episodes=LEARN_EPISODES), members)
    best = [r.metric for r in results]
    assert all(r.status == "completed" for r in results)
    # a random policy averages ~22; four seeds' mean has a spread of ~17 around ~110
    assert np.mean(best) > 70 and sum(b > 50 for b in best) >= 3, best
    for r in results:  # the weights of the best 100-episode window travel as an artifact
        assert r.extra["best_checkpoint_episode"] >= 100 and "best.pt" in r.artifacts


def test_cli_writes_a_run_folder_and_rejects_bad_options(tmp_path):
    out = tmp_path / "run"
    done = run_cli("train", "cartpole", "--episodes", "3", "--seed-list", "4,9", "--randomised", "--sim-time", "4",
                   "--out", str(out))
    assert done.returncode == 0, done.stderr
    doc = json.loads((out / "results.json").read_text())
    assert doc["settings"]["sim_time"] == 4 and [m["seed"] for m in doc["members"]] == [4, 9]
    assert all(m["membrane"]["sigma"] == 0.1 and len(m["episode_returns"]) == 3 for m in doc["members"])
    settings = DQNSettings(sim_time=4)
    for m in doc["members"]:
        data = (out / m["checkpoint"]).read_bytes()
        assert hashlib.sha256(data).hexdigest() == m["checkpoint_sha256"]
        state = torch.load(out / m["checkpoint"], weights_only=True)
        net = build_q_network(settings, [DQNMember(Membrane(0.5, 0.5, 0.2, 0.1), m["seed"])])
        net.load_state_dict(state)
        # the randomised membrane travels with the checkpoint, and it is this member's own draw
        torch.testing.assert_close(net.alpha_0, state["alpha_0"])
        assert state["alpha_0"].std() > 0
    assert "seed 4" in done.stdout and "completed" in done.stdout

    # an existing run folder is never overwritten
    again = run_cli("train", "cartpole", "--episodes", "3", "--out", str(out))
    assert again.returncode == 2 and "already exists" in again.stderr
    bad_dir = tmp_path / "bad"
    for args, message in ((["--beta", "1.2"], "beta must lie in [0, 1]"), (["--timing", "late"], "timing must be"),
                          (["--seeds", "2", "--seed-list", "1"], "either --seeds or --seed-list")):
        bad = run_cli("train", "cartpole", "--episodes", "2", "--out", str(bad_dir), *args)
        assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1  # one clear line
        assert bad.stderr.startswith("error: ") and message in bad.stderr
        assert not bad_dir.exists()  # nothing half-written


def test_chip_timing_at_t3_trains_although_the_first_layer_gets_no_gradient():
    """In the chip's timing (one step of delay per layer) T = 3 cannot carry the input to the readout within the
    window, so the first layer's weights get no gradient at all: the population still trains (that weight stays
    where it started), as `make demo`'s quick preset needs."""
    settings = dataclasses.replace(SHORT, sim_time=3, timing="chip")
    (result,) = train_population(settings, [A])
    assert result.error is None and len(result.episode_returns) == SHORT.episodes
