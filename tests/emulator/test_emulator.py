"""Fixed-point emulator: the spec's worked check, float-vs-integer agreement, Table 2 conversion,
bias quantisation, checkpoint errors and closed-loop scoring."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from snnsweep.agents.common import state_dict_bytes
from snnsweep.emulator import ChipEngine, ChipLayer, convert, load_checkpoint, score_checkpoint
from snnsweep.emulator.checkpoint import sha256_of
from snnsweep.emulator.convert import decays, power_of_two_scale, quantise_bias, quantise_weights
from snnsweep.emulator.energy import ENERGY_TABLE, ann_macs
from snnsweep.errors import UserError
from snnsweep.snn import Membrane, SpikingNetwork


def test_worked_check_of_the_spec():
    """The worked check of docs/EMULATOR.md: S = 64, alpha = beta = 0.5, theta = 1."""
    w = np.array([[0.5, -0.3], [1.2, 0.05]])  # [out, in], as written in the spec
    w_int, clipped = quantise_weights(w, 64.0, 254)
    assert w_int.tolist() == [[32, -20], [76, 4]] and clipped == 0
    du, dv, _, _ = decays(np.array([0.5]), np.array([0.5]))
    assert (du[0], dv[0]) == (2047, 2048)
    layer = ChipLayer(du=np.full(2, 2047), dv=np.full(2, 2048), vth=np.full(2, int(1.0 * 64)), weights=w_int.T)
    inputs = torch.tensor([[1, 0], [1, 1], [0, 0]]).unsqueeze(1)  # steps 1, 2, 3
    _, rec = ChipEngine([layer]).run(4, inputs=torch.cat([inputs, torch.zeros(1, 1, 2, dtype=torch.long)]), record="trace")
    u, v, s = (rec.trace[0][k][:, 0].tolist() for k in ("u", "v", "s"))
    assert u[1:4] == [[2048, 4864], [1792, 7552], [896, 3776]]
    assert v[1:4] == [[2048, 0], [2816, 0], [2304, 3776]]
    assert s[1:4] == [[0, 1], [0, 1], [0, 0]]
    # the float model with one step of delay, on the quantised weights, scaled by 4096, gives the same
    wf = w_int / 64.0
    syn, mem, x_prev = np.zeros(2), np.zeros(2), np.zeros(2)
    for t, x in enumerate([np.array([1, 0]), np.array([1, 1]), np.zeros(2), np.zeros(2)]):
        syn = 0.5 * syn + wf @ x_prev
        mem = 0.5 * mem + syn
        spk = mem > 1.0
        mem[spk] = 0
        if t >= 1:
            assert (syn * 4096).tolist() == u[t] and (mem * 4096).tolist() == v[t] and spk.astype(int).tolist() == s[t]
        x_prev = x


def representable_network(timing: str, sizes=(6, 16, 12, 3), seed: int = 3) -> SpikingNetwork:
    """Weights k/64 (even k up to 200), thresholds/decays that the integers hold exactly."""
    g = torch.Generator().manual_seed(seed)
    net = SpikingNetwork(list(sizes), [Membrane(0.5, 0.5, 1.0)], [seed], sim_time=6, timing=timing, readout="leaky")
    with torch.no_grad():
        for w in net.weights:
            k = 2 * torch.randint(-100, 101, w.shape, generator=g)
            k.view(-1)[0] = 200  # pins S = 64
            w.copy_(k / 64.0)
        for li, n in enumerate(net.hidden_widths):
            pick = lambda values: torch.tensor(values)[torch.randint(len(values), (1, 1, n), generator=g)]  # noqa: E731
            getattr(net, f"alpha_{li}").copy_(pick([0.0, 0.5, 1.0]))
            getattr(net, f"beta_{li}").copy_(pick([0.0, 0.5, 1.0]))
            getattr(net, f"theta_{li}").copy_(pick([0.25, 0.5, 1.0, 1.5]))
    return net


@pytest.mark.parametrize("timing", ["chip", "reference"])
def test_float_and_emulator_spike_identically_when_weights_are_representable(timing):
    net = representable_network(timing)
    chip = convert(net, sim_time=net.sim_time)
    assert chip.report.weight_scale == [64.0, 64.0, 64.0] and chip.report.weight_exp == [0, 0, 0]
    assert chip.report.max_weight_error[1:] == [0.0, 0.0] and chip.report.max_threshold_error[:2] == [0.0, 0.0]
    g = torch.Generator().manual_seed(0)
    x = torch.randint(0, 3, (64, 6), generator=g).float()  # small integers: the bias is exact too
    with torch.no_grad():
        mem, rec_f = net(x.unsqueeze(0), record="raster")
    bias = torch.round(x.double() @ chip.input_weights * chip.uv_scale[0]).long()
    _, _, eff = quantise_bias(x.double() @ chip.input_weights * chip.uv_scale[0])
    assert torch.equal(eff, bias)
    v, rec_c = ChipEngine(chip.layers).run(net.sim_time - 1, bias=eff, timing=timing, record="raster")
    for li in range(2):
        float_raster = rec_f.raster[li][:, 0].bool()  # [updates, B, N]
        assert torch.equal(rec_c.raster[li], float_raster), f"layer {li} spikes differ"
        assert 0 < float_raster.float().mean() < 0.9  # the comparison is not vacuous
    assert torch.equal(v.double(), mem[0].double() * chip.readout_scale)


TABLE2 = {  # env: (alpha, beta, theta) of the paper's Table 2
    "Ant-v5": (0.5, 0.5, 2.5),
    "HalfCheetah-v5": (0.3, 0.3, 0.8),
    "Hopper-v5": (0.5, 0.5, 2.0),
    "Pendulum-v1": (0.5, 0.5, 1.0),
}
TABLE2_INTEGERS = {  # du, dv, vth at S = 256
    "Ant-v5": (2047, 2048, 640),
    "HalfCheetah-v5": (2866, 2867, 204),
    "Hopper-v5": (2047, 2048, 512),
    "Pendulum-v1": (2047, 2048, 256),
}


@pytest.mark.parametrize("env", sorted(TABLE2))
def test_conversion_of_table2_membranes(env):
    alpha, beta, theta = TABLE2[env]
    net = SpikingNetwork([6, 8, 8, 2], [Membrane(alpha, beta, theta)], [1], sim_time=5, readout="integrate")
    with torch.no_grad():
        for w in net.weights:
            w.clamp_(-0.5, 0.5).view(-1)[0] = 0.5  # max |W| = 0.5 -> S = 256
    chip = convert(net, sim_time=5)
    du, dv, vth = TABLE2_INTEGERS[env]
    for layer in chip.layers[:2]:
        assert set(layer.dv.tolist()) == {dv} and set(layer.vth.tolist()) == {vth}
    assert set(chip.layers[1].du.tolist()) == {du}
    assert chip.report.weight_scale == [256.0] * 3 and chip.report.uv_scale == [64.0 * 256] * 3
    readout = chip.layers[2]  # TD3: alpha 0 -> full current decay, beta 1 -> no voltage decay, never spikes
    assert readout.vth is None and set(readout.du.tolist()) == {4095} and set(readout.dv.tolist()) == {0}
    rep = chip.report
    assert max(rep.max_weight_error[1:]) <= 1 / 256 + 1e-12  # even mantissas: error at most 1/S
    assert rep.saturated == {"weights": 0, "du": 0, "dv": 0, "vth": 0}


def test_randomised_thresholds_convert_per_neuron():
    net = SpikingNetwork([4, 32, 32, 2], [Membrane(0.5, 0.5, 1.0, sigma=0.1)], [7], sim_time=5)
    chip = convert(net, sim_time=5)
    s = chip.report.weight_scale[1]
    theta = net.theta_1.reshape(-1).double().numpy()
    assert len(set(chip.layers[1].vth.tolist())) > 5
    np.testing.assert_array_equal(chip.layers[1].vth, np.floor(theta * s).astype(np.int64))
    assert chip.report.max_threshold_error[1] < 1 / s
    alpha = net.alpha_1.reshape(-1).double().numpy()
    np.testing.assert_array_equal(chip.layers[1].du, np.round(4096 * (1 - alpha)).astype(np.int64) - 1)


def test_threshold_too_large_for_17_bits_lowers_the_weight_exponent():
    net = SpikingNetwork([4, 8, 8, 2], [Membrane(0.5, 0.5, 1000.0)], [1], sim_time=5)
    with torch.no_grad():
        for w in net.weights:
            w.mul_(1e-3)
    chip = convert(net, sim_time=5)
    s_w = chip.report.weight_scale[1]
    assert 1000 * s_w > 2**17 - 1  # the plain mapping would not fit
    assert chip.report.weight_exp[1] < 0 and max(chip.layers[1].vth) <= 2**17 - 1
    assert chip.report.uv_scale[1] == 64 * s_w * 2.0 ** chip.report.weight_exp[1]
    assert any("threshold" in n for n in chip.report.notes)


def test_worst_case_current_lowers_the_weight_exponent_so_nothing_wraps():
    net = SpikingNetwork([4, 400, 400, 2], [Membrane(1.0, 1.0, 1.0)], [1], sim_time=5)
    with torch.no_grad():
        for w in net.weights:
            w.fill_(0.5)  # S = 256; 400 aligned inputs x 64 x 256 x 4 updates would reach 2**23.6
    chip = convert(net, sim_time=5)
    assert chip.report.weight_scale[1] == 256 and chip.report.weight_exp[1] == -1
    assert any("worst-case current" in n for n in chip.report.notes)
    bias = torch.full((2, 400), 4095 << 7, dtype=torch.long)  # every first-layer neuron spikes every step
    _, rec = ChipEngine(chip.layers).run(4, bias=bias)
    assert rec.spike_counts[0].min() == 4 and sum(w.sum() for w in rec.wraps) == 0


def test_bias_quantisation_mantissa_and_exponent():
    values = torch.tensor([4095.0, 4096.0, -4096.0, -4097.0, 524160.0, 1e7, 100.4, -3.0])
    mant, exp, eff = quantise_bias(values)
    assert mant.tolist() == [4095, 2048, -4096, -2048, 4095, 4095, 100, -3]
    assert exp.tolist() == [0, 1, 0, 1, 7, 7, 0, 0]
    assert eff.tolist() == [4095, 4096, -4096, -4096, 524160, 524160, 100, -3]


def test_power_of_two_scale():
    assert power_of_two_scale(0.5, 254) == 256 and power_of_two_scale(1.2, 254) == 128
    assert power_of_two_scale(254, 254) == 1 and power_of_two_scale(300, 254) == 0.5
    assert power_of_two_scale(0.0, 254) == 1


def test_energy_table_is_the_documented_one():
    assert ENERGY_TABLE["loihi_synaptic_op"].picojoules == 23.6
    assert (ENERGY_TABLE["loihi_neuron_update_inactive"].picojoules, ENERGY_TABLE["loihi_neuron_update_active"].picojoules) == (52, 81)
    assert ENERGY_TABLE["fp32_mac"].picojoules == pytest.approx(3.7 + 0.9)
    assert ann_macs([4, 64, 64, 2]) == 4 * 64 + 64 * 64 + 64 * 2


# --- checkpoints ---------------------------------------------------------------------------------

def write_checkpoint(tmp_path, state) -> tuple[str, str]:
    data = state_dict_bytes(state)
    path = tmp_path / "member.pt"
    path.write_bytes(data)
    return str(path), sha256_of(data)


def test_checkpoint_round_trip_and_sha256(tmp_path):
    net = representable_network("chip")
    path, digest = write_checkpoint(tmp_path, net.state_dict())
    state = load_checkpoint(path, sha256=digest)
    assert torch.equal(state["weights.1"], net.weights[1].detach())
    with pytest.raises(UserError, match="sha256 mismatch"):
        load_checkpoint(path, sha256="0" * 64)


def test_bad_checkpoints_get_clear_errors(tmp_path):
    with pytest.raises(UserError, match="checkpoint not found"):
        load_checkpoint(tmp_path / "nope.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"this is not a torch file")
    with pytest.raises(UserError, match="is not a checkpoint"):
        load_checkpoint(junk)
    listed = tmp_path / "list.pt"
    torch.save([torch.zeros(2)], listed)
    with pytest.raises(UserError, match="expected a dict of named tensors"):
        load_checkpoint(listed)


def test_wrong_shapes_are_named(tmp_path):
    net = SpikingNetwork([4, 16, 16, 2], [Membrane(0.5, 0.5, 1.0)], [1], sim_time=3)
    state = net.state_dict()
    config = {"env_id": "CartPole-v1", "sim_time": 3, "sizes": [4, 16, 8, 2]}
    with pytest.raises(UserError, match=r"'weights.1' has shape \(1, 16, 16\), expected \(1, 16, 8\)"):
        score_checkpoint(state, config, episodes=1)
    with pytest.raises(UserError, match="do not fit the network input"):
        score_checkpoint(state, {"env_id": "CartPole-v1", "sim_time": 3, "encoding": "two-neuron"}, episodes=1)
    from snnsweep.agents.ann import PopulationMLP

    ann = PopulationMLP([4, 16, 16, 2], [0]).state_dict()
    with pytest.raises(UserError, match="an ANN"):
        score_checkpoint(ann, {"env_id": "CartPole-v1", "sim_time": 3}, episodes=1)
    state.pop("theta_1")
    with pytest.raises(UserError, match="lacks 'theta_1'"):
        score_checkpoint(state, {"env_id": "CartPole-v1", "sim_time": 3}, episodes=1)
    with pytest.raises(UserError, match="needs 'sim_time'"):
        score_checkpoint(net.state_dict(), {"env_id": "CartPole-v1"}, episodes=1)


# --- closed loop ---------------------------------------------------------------------------------

def test_score_checkpoint_cartpole_closed_loop():
    net = SpikingNetwork([4, 32, 32, 2], [Membrane(0.5, 0.5, 0.5)], [5], sim_time=5, timing="chip")
    config = {"env_id": "CartPole-v1", "sim_time": 5, "timing": "chip", "readout": "leaky"}
    r = score_checkpoint(net.state_dict(), config, episodes=4, seed=11)
    assert r == {**score_checkpoint(net.state_dict(), config, episodes=4, seed=11), "wall_time_s": r["wall_time_s"]}
    assert len(r["emulated_returns"]) == 4 and len(r["float_returns"]) == 4
    assert r["inferences"] == sum(r["emulated_returns"])  # CartPole: reward 1 per step, one inference per step
    assert r["float_same_timing_return_mean"] == r["float_return_mean"]  # trained in chip timing
    assert 0.8 <= r["action_agreement"] <= 1.0
    assert r["retention"] == pytest.approx(r["emulated_return_mean"] / r["float_return_mean"])
    # energy: the documented table applied to the counted operations
    spikes, synops, updates = r["spikes_per_inference"], r["synaptic_ops_per_inference"], r["neuron_updates_per_inference"]
    assert updates == 4 * (32 + 32 + 2)
    expected = synops * 23.6 + spikes * 81 + (updates - spikes) * 52 + spikes * 1.7
    assert r["energy_chip_nj"] == pytest.approx(expected / 1e3)
    assert r["energy_ann_nj"] == pytest.approx(ann_macs([4, 32, 32, 2]) * 4.6 / 1e3)
    assert sum(f * 32 * 5 for f in r["firing_rates"]) == pytest.approx(spikes)  # rates: per neuron per step of T
    assert synops > 0 and 0 < r["firing_rates"][0] < 1
    assert r["quantisation"]["weight_exp"] == [0, 0, 0]
    # the dashboards and `results` read these keys of a stored score: keep the producer and readers in step
    from snnsweep.dashboards.emulator import SCORE_COLUMNS

    assert set(SCORE_COLUMNS) <= set(r)


def test_score_checkpoint_td3_pendulum_integrating_readout():
    """TD3 checkpoints: integrating readout, action = tanh(mem) * max_action, input obs / obs_max."""
    net = SpikingNetwork([6, 64, 48, 1], [Membrane(0.5, 0.5, 1.0)], [2], sim_time=5, readout="integrate")
    state = net.state_dict()
    state["obs_max"] = torch.tensor([[1.0, 1.0, 8.0]])
    config = {"env": "pendulum", "sim_time": 5, "timing": "reference", "readout": "integrate", "encoding": "two-neuron"}
    r = score_checkpoint(state, config, episodes=1, timing="reference")
    assert r["env_id"] == "Pendulum-v1" and r["inferences"] == 200
    assert r["action_agreement"] is None and 0 <= r["action_error"] < 0.5
    assert r["emulated_return_mean"] < 0 and r["retention"] is not None
    # delay-free engine vs float in the same (reference) timing: only quantisation differs
    assert r["retention_same_timing"] == r["retention"]
    chip = score_checkpoint(state, config, episodes=1)  # default: chip timing
    assert chip["timing"] == "chip" and chip["trained_timing"] == "reference"
    assert chip["float_return_mean"] == r["float_return_mean"]  # same seeds, same float model


def test_range_checks_the_engine_skips_could_not_have_fired():
    """ChipEngine skips a layer's wrap / saturation check when its bounds say it cannot fire: over
    random chains, with wrapping and saturating ones among them, skipping changes no integer."""
    g = np.random.default_rng(0)
    skipped = fired = 0
    for _case in range(40):
        widths = [int(n) for n in g.integers(3, 12, size=3)]
        layers = []
        for li, n in enumerate(widths):
            w = None if li == 0 else g.integers(-256, 255, size=(widths[li - 1], n)) // 2 * 2
            layers.append(ChipLayer(du=g.integers(-1, 4096, n), dv=g.integers(0, 4097, n),
                                    vth=None if li == len(widths) - 1 else g.integers(0, 3000, n), weights=w,
                                    weight_exp=int(g.integers(-3, 8)) if li else 0, bias=g.integers(-2000, 2000, n)))
        bias = torch.as_tensor(g.integers(-(2**19), 2**19, size=(4, widths[0]))) << int(g.integers(0, 5))
        engine = ChipEngine(layers)
        checks = engine._checks(7, bias)
        skipped += sum(not c for pair in checks for c in pair)
        every = ChipEngine(layers)
        every._checks = lambda steps, bias: [(True, True)] * len(layers)
        for timing in ("chip", "reference"):
            (v, rec), (v1, rec1) = (e.run(7, bias=bias, timing=timing, record="trace") for e in (engine, every))
            assert torch.equal(v, v1) and torch.equal(rec.synaptic_ops, rec1.synaptic_ops)
            for a, b in [(rec.spike_counts, rec1.spike_counts), (rec.saturations, rec1.saturations), (rec.wraps, rec1.wraps)]:
                assert all(torch.equal(x, y) for x, y in zip(a, b))
            for a, b in zip(rec.trace, rec1.trace):
                assert all(torch.equal(a[k], b[k]) for k in ("u", "v", "s"))
            fired += int(sum(x.sum() for x in rec1.wraps) > 0) + int(sum(x.sum() for x in rec1.saturations) > 0)
    assert skipped > 20 and fired > 20, (skipped, fired)  # both happen: the comparison is not vacuous


def test_the_emulator_config_names_environments_as_the_agents_do():
    """Short names and ids of the TD3 environments (snnsweep.envs.ids), CartPole versions; nothing else."""
    from snnsweep.emulator.score import ScoreConfig

    assert ScoreConfig.from_dict({"env": "hopper", "sim_time": 3}).env_id == "Hopper-v5"
    assert ScoreConfig.from_dict({"env_id": "Pendulum-v1", "sim_time": 3}).env_id == "Pendulum-v1"
    assert ScoreConfig.from_dict({"env_id": "CartPole-v0", "sim_time": 3}).env_id == "CartPole-v0"
    with pytest.raises(UserError, match=r"unknown environment 'MountainCar-v0'; expected one of pendulum, .*CartPole-v1"):
        ScoreConfig.from_dict({"env_id": "MountainCar-v0", "sim_time": 3})
