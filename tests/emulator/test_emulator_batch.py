"""Scoring a population at once: every member's score equals its score alone, bit for bit; the
stacked engine and the member-axis float module equal their one-network counterparts; the sweep
worker scores a population in one batch and records its wall time; every preset scores by default."""
from __future__ import annotations

import dataclasses

import pytest
import torch

from snnsweep.agents.common import MemberResult, state_dict_bytes
from snnsweep.emulator import ChipEngine, convert, score_checkpoint
from snnsweep.emulator.score import MemberNetworks, prepare_member, score_members
from snnsweep.snn import Membrane, SpikingNetwork

BATCH_ONLY = ("wall_time_s", "scored_together")  # the batch's, not the member's


def cartpole_controller(gain: list[float], alpha: float, theta: float, sim_time: int, seed: int) -> dict[str, torch.Tensor]:
    """A spiking CartPole policy by hand: push right when gain . obs > 0, routed through two spiking
    layers. Episodes of many lengths (an untrained net's all last ~10 steps), so a batch's live rows
    shrink unevenly."""
    net = SpikingNetwork([4, 16, 16, 2], [Membrane(alpha, alpha, theta)], [seed], sim_time, "reference", "leaky")
    gain = torch.tensor(gain)
    w0 = torch.cat([20 * gain[:, None].expand(4, 8), -20 * gain[:, None].expand(4, 8)], dim=1)
    w1 = torch.block_diag(torch.full((8, 8), 0.5), torch.full((8, 8), 0.5))
    w2 = torch.zeros(16, 2)
    w2[:8, 1], w2[8:, 0] = 0.1, 0.1
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for w, base in zip(net.weights, (w0, w1, w2)):
            w.copy_((base * (1 + 0.2 * torch.randn(base.shape, generator=g)))[None])
    return net.state_dict()


def without(score: dict, keys=BATCH_ONLY) -> dict:
    return {k: v for k, v in score.items() if k not in keys}


def assert_batched_equals_alone(states, configs, **kwargs) -> list[dict]:
    batched = score_members(states, configs, **kwargs)
    for state, config, together in zip(states, configs, batched):
        alone = score_checkpoint(state, config, **kwargs)
        assert alone["scored_together"] == 1
        assert without(together) == without(alone)
    return batched


CARTPOLE = {"env_id": "CartPole-v0", "sim_time": 6, "timing": "reference", "readout": "leaky", "encoding": "one-neuron"}


def test_batched_cartpole_scores_equal_one_at_a_time():
    gains = [[0.1, 0.5, 10.0, 2.0], [0.0, 0.0, 0.2, 1.0], [0.0, 0.0, 1.0, 0.0]]  # ~200, ~150, ~40 steps
    states = [cartpole_controller(g, a, 0.5, 6, seed) for seed, (g, a) in enumerate(zip(gains, [0.5, 0.9, 0.3]))]
    states.append(SpikingNetwork([4, 16, 16, 2], [Membrane(0.7, 0.7, 0.3)], [9], 6, "reference", "leaky").state_dict())
    scores = assert_batched_equals_alone(states, [CARTPOLE] * 4, episodes=3, seed=5)  # engine: chip timing
    assert {s["scored_together"] for s in scores} == {4}
    lengths = {r for s in scores for r in s["emulated_returns"]}
    assert max(lengths) == 200 and min(lengths) < 20 and len(lengths) >= 6  # episodes end at many different steps
    assert any(s["float_same_timing_return_mean"] != s["float_return_mean"] for s in scores)  # both timings ran
    assert any(s["action_agreement"] < 1 for s in scores) and all(s["spikes_per_inference"] > 0 for s in scores)


def test_batched_td3_scores_equal_one_at_a_time():
    """Integrating readout, tanh actions, per-member obs_max and randomised membranes; a 300 -> 1 readout
    (as the paper's actor: a matmul torch rounds differently at other batch sizes)."""
    states = []
    for k in range(2):
        net = SpikingNetwork([6, 300, 1], [Membrane(0.5, 0.5, 0.5, sigma=0.1 * k)], [k], 3, "reference", "integrate",
                             weight_scale=3.0)
        state = net.state_dict()
        state["obs_max"] = torch.tensor([[1.0, 1.0, 8.0]]) * (1 + k)
        states.append(state)
    config = {"env_id": "Pendulum-v1", "sim_time": 3, "timing": "reference", "readout": "integrate", "encoding": "two-neuron"}
    scores = assert_batched_equals_alone(states, [config] * 2, episodes=2)
    assert scores[0]["action_error"] != scores[1]["action_error"] and all(s["action_error"] > 0 for s in scores)


def test_members_of_different_shapes_are_batched_apart_in_order():
    short = dict(CARTPOLE, sim_time=3)
    states = [SpikingNetwork([4, 16, 16, 2], [Membrane(0.5, 0.5, 0.2)], [s], c["sim_time"], "reference").state_dict()
              for s, c in enumerate([CARTPOLE, short, CARTPOLE, short])]
    scores = assert_batched_equals_alone(states, [CARTPOLE, short, CARTPOLE, short], episodes=2, timing="reference")
    assert [s["sim_time"] for s in scores] == [6, 3, 6, 3] and {s["scored_together"] for s in scores} == {2}


def test_stacked_engine_equals_each_network_alone():
    nets = [SpikingNetwork([5, 12, 10, 3], [Membrane(0.5, 0.6, th)], [k], 6) for k, th in enumerate([0.5, 1.0, 900.0])]
    with torch.no_grad():
        nets[2].weights[1].mul_(1e-3)  # a threshold beyond 17 bits: this member's weight exponent is lowered
    chips = [convert(n, sim_time=6) for n in nets]
    assert len({c.report.weight_exp[1] for c in chips}) > 1  # per-member exponents in one stacked engine
    g = torch.Generator().manual_seed(1)
    bias = torch.randint(-3000, 9000, (3, 7, 12), generator=g) << 3
    stacked = ChipEngine.stacked([c.layers for c in chips])
    for timing in ("chip", "reference"):
        v, rec = stacked.run(5, bias=bias, timing=timing, record="raster")
        for m, chip in enumerate(chips):
            v1, rec1 = ChipEngine(chip.layers).run(5, bias=bias[m], timing=timing, record="raster")
            assert torch.equal(v[m], v1) and torch.equal(rec.synaptic_ops[m], rec1.synaptic_ops)
            for got, want in [(rec.spike_counts, rec1.spike_counts), (rec.saturations, rec1.saturations),
                              (rec.wraps, rec1.wraps)]:
                assert all(torch.equal(a[m], b) for a, b in zip(got, want))
            assert all(torch.equal(a[:, m], b) for a, b in zip(rec.raster, rec1.raster))
        assert rec.spike_counts[0].sum() > 0 and rec.synaptic_ops.sum() > 0
    with pytest.raises(ValueError, match="member axis"):
        stacked.run(5, bias=bias[0])


@pytest.mark.parametrize("sizes, readout", [([8, 64, 64, 2], "leaky"), ([6, 400, 300, 1], "integrate")])
def test_member_networks_compute_each_member_alone_on_its_live_rows(sizes, readout):
    """A [P, W] bmm would not (at 400/300 it differs in the last bits): each member must see only its rows."""
    env = "CartPole-v0" if readout == "leaky" else "Pendulum-v1"
    config = {"env_id": env, "sim_time": 5, "timing": "chip", "readout": readout, "encoding": "two-neuron"}
    states = [SpikingNetwork(sizes, [Membrane(0.4 + 0.2 * k, 0.5, 0.3)], [k], 5, "chip", readout).state_dict()
              for k in range(4)]
    net = MemberNetworks([prepare_member(s, config) for s in states], torch.device("cpu"))
    x = torch.rand(4, 5, sizes[0], generator=torch.Generator().manual_seed(2)) * 3
    net.rows = [5, 1, 0, 3]
    alone = SpikingNetwork(sizes, [Membrane(0.5, 0.5, 1.0)], [0], 5, "chip", readout)
    with torch.no_grad():
        mem, rec = net(x, record="counts")
        for m, n in enumerate(net.rows):
            alone.load_state_dict(states[m])
            want, want_rec = alone(x[m : m + 1, :n], record="counts")
            assert torch.equal(mem[m, :n], want[0])
            assert all(torch.equal(c[m, :n], w[0]) for c, w in zip(rec.counts, want_rec.counts))
    assert rec.counts[0][:, :1].sum() > 0


# --- the sweep worker ----------------------------------------------------------------------------

def smoke_population():
    from snnsweep.spec import find_spec, load_spec
    from snnsweep.sweep.grid import expand
    from snnsweep.sweep.populations import split_populations

    spec = load_spec(find_spec("cartpole", "grid"), "smoke")
    plans = expand(spec)
    return split_populations(spec, plans, list(range(1, len(plans) + 1)), workers=1)[0]


def test_worker_scores_a_population_in_one_batch_and_records_its_wall_time():
    from snnsweep.sweep.worker import emulator_config, emulator_scores

    pop = dataclasses.replace(smoke_population(), emulator_episodes=3)
    sizes = [4 if pop.plans[0].encoding == "one-neuron" else 8, 64, 64, 2]
    nets = [SpikingNetwork(sizes, [Membrane(p.alpha, p.beta, p.threshold)], [i], p.sim_time, p.timing)
            for i, p in enumerate(pop.plans)]
    results = [MemberResult("completed", checkpoint=state_dict_bytes(n.state_dict())) for n in nets]
    results.append(MemberResult("completed", checkpoint=state_dict_bytes({"weights.0": torch.zeros(1, 3, 3)})))
    pop = dataclasses.replace(pop, plans=pop.plans + pop.plans[:1], trial_ids=pop.trial_ids + [99])
    scores = emulator_scores(pop, results, device=None)
    good, bad = scores[:-1], scores[-1]
    assert "not a spiking network" in bad["error"]  # a broken checkpoint does not stop the others
    walls = {s["emulator_wall_s"] for s in scores}
    assert len(walls) == 1 and walls.pop() > 0 and {s["emulator_members"] for s in scores} == {len(scores)}
    assert {s["scored_together"] for s in good} == {len(good)}
    for i, (net, score) in enumerate(zip(nets, good)):
        alone = score_checkpoint(net.state_dict(), emulator_config(pop, i), episodes=3)
        assert without(score, BATCH_ONLY + ("emulator_wall_s", "emulator_members")) == without(alone)
    assert emulator_scores(dataclasses.replace(pop, emulator_episodes=0), results, device=None) == [None] * len(results)


def test_every_preset_of_every_study_scores_on_the_emulator():
    from snnsweep.optuna.spec import load_optuna_spec
    from snnsweep.spec import load_spec, sweeps_dir

    specs = sorted(sweeps_dir().glob("*.toml"))
    assert {p.stem.split("-")[0] for p in specs} >= {"cartpole", "td3", "optuna"}
    for path in specs:
        load = load_optuna_spec if path.stem.startswith("optuna") else load_spec
        for preset in load(path).presets:
            episodes = load(path, preset).execution.emulator_episodes
            assert episodes >= (1 if preset == "smoke" else 10), f"{path.name} [{preset}]: {episodes}"
