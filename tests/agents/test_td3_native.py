"""The native spiking TD3 actor: the same readout membranes, spike counts and weight gradients as the
torch path (against float64 autograd, both timings, uniform and randomised membranes, one- and
two-neuron encoding, odd widths and batches), the same TD3 update of a population to float rounding,
the default where it applies, and the torch path where it does not."""
from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from snnsweep.agents import hardware
from snnsweep.agents.td3 import TD3Member, TD3Population, TD3Settings
from snnsweep.agents.td3.native import NativeActor
from snnsweep.snn import Membrane, SpikingNetwork, encode, encoded_size

MEMBRANES = [Membrane(0.5, 0.5, 1.0), Membrane(0.3, 0.3, 0.8, sigma=0.1), Membrane(0.5, 0.5, 2.0, sigma=0.1)]


def actor(sim_time, timing, encoding, hidden, obs_dim=11, act_dim=3):
    return SpikingNetwork([encoded_size(obs_dim, encoding), *hidden, act_dim], MEMBRANES, [3, 4, 5], sim_time,
                          timing=timing, readout="integrate")


def inputs(net, encoding, rows, seed):
    g = torch.Generator().manual_seed(seed)
    obs = torch.rand(net.num_members, rows, 11, generator=g) * 2 - 1
    return encode(obs, encoding)


@pytest.mark.parametrize("timing", ["reference", "chip"])
@pytest.mark.parametrize("sim_time,encoding,hidden,rows", [
    (2, "one-neuron", (64, 48), 9),  # one update: chip timing's readout sees no spike
    (5, "two-neuron", (400, 300), 100),  # the paper's actor and batch
    (4, "two-neuron", (33, 17), 13),  # odd widths; a batch no multiple of the row block
    (10, "one-neuron", (64, 64), 1),  # one row: inference
])
def test_native_actor_equals_autograd_to_float_rounding(timing, sim_time, encoding, hidden, rows):
    """Forward: the torch forward's membranes to float rounding and its spike counts exactly. Backward:
    against float64 autograd, the native float32 error is of the torch path's float32 size."""
    net = actor(sim_time, timing, encoding, hidden)
    native = NativeActor(net, copy.deepcopy(net))
    x = inputs(net, encoding, rows, sim_time)
    mem, counts = native.forward(x, spikes=True)
    ref, rec = net(x, record="counts")
    torch.testing.assert_close(mem, ref, rtol=1e-5, atol=1e-5)
    assert torch.equal(counts, torch.stack(rec.counts, dim=-1))
    g_out = torch.randn(mem.shape, generator=torch.Generator().manual_seed(1))
    grads = native.backward(x, g_out)
    ref_grads = autograd_gradients(net, x, g_out, torch.float64)
    f32_grads = autograd_gradients(net, x, g_out, torch.float32)
    for i, (g, ref64, f32) in enumerate(zip(grads, ref_grads, f32_grads)):
        assert g.shape == ref64.shape
        scale = ref64.abs().max().item()
        native_error = (g.double() - ref64).abs().max().item()
        torch_error = (f32.double() - ref64).abs().max().item()
        if scale == 0:  # chip timing at T = 2: no spike reaches the readout, no weight gets a gradient
            assert native_error == 0 and torch_error == 0, i
            continue
        assert native_error <= max(10 * torch_error, 1e-6 * scale), (i, native_error, torch_error, scale)
        assert native_error <= 1e-4 * scale, (i, native_error, scale)


def autograd_gradients(net, x, g_out, dtype):
    """d(sum g_out * net(x))/d weights through the torch path, in `dtype`."""
    copy_ = copy.deepcopy(net).to(dtype)
    out, _ = copy_(x.to(dtype))
    (out * g_out.to(dtype)).sum().backward()
    return [torch.zeros_like(w) if w.grad is None else w.grad for w in copy_.weights]


def test_the_target_weights_are_read_in_place():
    """The target actor's pointers follow the in-place target update (lerp), as Adam's steps follow the online."""
    net = actor(5, "reference", "two-neuron", (32, 24))
    target = copy.deepcopy(net)
    native = NativeActor(net, target)
    x = inputs(net, "two-neuron", 5, 0)
    with torch.no_grad():
        torch._foreach_lerp_(list(target.parameters()), [p * 3.0 for p in net.parameters()], 0.5)
    torch.testing.assert_close(native.forward(x, target=True)[0], target(x)[0], rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match=r"x has shape \(3, 5, 10\), expected \(3, 5, 22\)"):
        native.forward(x[:, :, :10])


def population(native: bool, env="pendulum", variants=("snn-uniform", "snn-random", "ann"), **kw):
    members = [TD3Member(v, None, s) for s, v in enumerate(variants)]
    s = TD3Settings(env=env, steps=1000, warmup_steps=100, batch_size=32, hidden=(48, 32), eval_every=0,
                    replay_size=500, compile=False, native_actor=native, **{"matmul_dtype": "float32", **kw})
    return TD3Population(s, members)


def test_a_population_update_is_the_torch_paths_to_float_rounding():
    """The same population from the same state, one step with an actor update: losses and every
    weight the same to float rounding (the ANN member bit for bit: its actor never leaves torch)."""
    pops = [population(native) for native in (True, False)]
    assert [p.backends["actor"] for p in pops] == ["native", "torch"]
    for pop in pops:
        for _ in range(101):  # warm-up, then the first critic update
            pop.step()
    nat, ref = pops
    torch.testing.assert_close(nat.last_critic_loss, ref.last_critic_loss, rtol=1e-5, atol=1e-6)
    for pop in pops:
        pop.step()  # the second critic update, with an actor and target update
    torch.testing.assert_close(nat.last_actor_loss, ref.last_actor_loss, rtol=1e-5, atol=1e-6)
    assert nat.last_actor_loss[2] == ref.last_actor_loss[2]
    for (name, p), q in zip(nat.actor.named_parameters(), ref.actor.parameters()):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6, msg=name)
    for p, q in zip(nat.critics.parameters(), ref.critics.parameters()):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
    for p, q in zip(nat.actor.ann.parameters(), ref.actor.ann.parameters()):
        assert torch.equal(p, q)
    for pop in pops:
        pop.close()


def test_the_native_actor_is_the_default_only_where_it_applies():
    assert population(True).backends == {"actor": "native", "critics": "torch-eager"}
    assert population(False).backends["actor"] == "torch"
    assert population(True, variants=("ann", "ann")).native is None  # no spiking member
    assert population(False, matmul_dtype="bfloat16").actor.snn.matmul_dtype == torch.bfloat16  # torch actor: bf16


def test_bf16_runs_the_critics_in_bf16_beside_the_exact_native_actor():
    """With bf16 matmuls the native actor still runs (its spike products are sums of weight rows: nothing for bf16
    to speed up), float32 and exact; the critics and the ANN actor multiply in bf16 through their copies. From the
    same start as a float32 population the spiking members act bit for bit alike, and the losses differ only by
    bf16's rounding."""
    bf, f32 = population(True, matmul_dtype="bfloat16"), population(True)
    assert bf.backends["actor"] == "native" and bf.actor.snn.matmul_dtype is None
    assert bf.actor.ann.matmul_dtype == torch.bfloat16 and bf.critics.matmul_dtype == torch.bfloat16
    assert sorted(bf.actor_w.tensors) == ["ann.weights.0", "ann.weights.1", "ann.weights.2"]  # no copy of the spiking weights
    assert len(bf.critics_w.tensors) == 3 and all(t.dtype == torch.bfloat16 for t in bf.critics_w.tensors.values())
    obs = torch.rand(3, 7, bf.obs_dim, generator=torch.Generator().manual_seed(2)) * 2 - 1
    snn = bf.actor.snn_rows
    assert torch.equal(bf.policy(obs)[snn], f32.policy(obs)[snn])
    assert not torch.equal(bf.policy(obs)[bf.actor.ann_rows], f32.policy(obs)[bf.actor.ann_rows])  # bf16 really runs
    for pop in (bf, f32):
        for _ in range(102):  # warm-up (the same transitions: uniform actions), two critic updates, one actor update
            pop.step()
    for a, b in ((bf.last_critic_loss, f32.last_critic_loss), (bf.last_actor_loss, f32.last_actor_loss)):
        assert not torch.equal(a, b)
        torch.testing.assert_close(a, b, rtol=3e-2, atol=1e-3)
    for pop in (bf, f32):
        pop.close()


def test_a_trained_member_records_its_backends():
    from snnsweep.agents.td3 import train_population

    s = TD3Settings(env="pendulum", steps=150, warmup_steps=100, batch_size=16, hidden=(16, 16), eval_every=0,
                    final_eval_episodes=1, replay_size=200, compile=False)
    results = train_population(s, [TD3Member("snn-uniform", None, 0), TD3Member("ann", None, 1)])
    assert [r.status for r in results] == ["completed"] * 2
    assert all(r.extra["backends"] == {"actor": "native", "critics": "torch-eager"} for r in results)
    assert s.matmul_dtype == "auto"  # the default, recorded as what it resolved to on this processor
    assert all(r.extra["matmul_dtype"] == hardware.fast_matmul_dtype("cpu") for r in results)
    assert all(np.isfinite(r.metric) for r in results)
    # the wall time by phase: 100 warm-up steps, then the first policy_delay (2) updates, which compile the
    # losses where they are compiled, apart from the 48 steps that a longer budget repeats
    t = results[0].extra["timings"]
    assert t == results[1].extra["timings"]  # one population, one record
    assert t["learn_steps"] == 150 - 100 - s.policy_delay
    assert t["warmup_s"] > 0 and t["first_updates_s"] > 0 and t["learn_s"] > 0
