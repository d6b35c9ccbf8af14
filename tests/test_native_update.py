"""The native DQN kernels: the same losses and weight gradients as autograd through the torch path
(both timings, every simulation time's edge cases, odd widths and batches, randomised membranes),
the same greedy actions and spike counts as the torch forward, the same Adam steps, the default
where it applies, and the torch path after one notice where it cannot build."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest
import torch

from snnsweep.agents import native_update
from snnsweep.agents.dqn import (
    DQNMember,
    DQNPopulation,
    DQNSettings,
    WorkingSet,
    build_q_network,
    greedy_actions,
    q_forward,
    td_losses,
)
from snnsweep.errors import UserError
from snnsweep.snn import Membrane, encode
from snnsweep.spec import find_spec, load_spec, parse_spec
from snnsweep.sweep.grid import expand
from snnsweep.sweep.populations import split_populations
from test_dqn import random_batch

GAMMA = 0.99
MEMBERS = [DQNMember(Membrane(0.2 + 0.15 * i, 0.3 + 0.1 * i, 0.1 + 0.1 * i, sigma=0.1 * (i % 2)), seed=i)
           for i in range(4)]


def autograd_update(net, params, target, buffers, batch, encoding, dtype=torch.float32):
    """(losses, weight gradients) of the torch path, in `dtype`."""
    leaves = {n: p.detach().to(dtype).requires_grad_(True) for n, p in params.items()}
    cast = {n: b.to(dtype) for n, b in buffers.items()}
    tg = {n: t.detach().to(dtype) for n, t in target.items()}
    part = {k: v.to(dtype) if v.is_floating_point() else v for k, v in batch.items()}
    losses = td_losses(net, {**leaves, **cast}, {**tg, **cast}, part, GAMMA, encoding)
    losses.sum().backward()
    grads = [leaves[f"weights.{i}"].grad for i in range(len(net.weights))]
    return losses.detach(), [torch.zeros_like(leaves[f"weights.{i}"]) if g is None else g for i, g in enumerate(grads)]


def problem(sim_time, timing, encoding, hidden=(64, 64), batch=32):
    settings = DQNSettings(sim_time=sim_time, timing=timing, encoding=encoding, hidden=hidden)
    net = build_q_network(settings, MEMBERS)
    params = dict(net.named_parameters())
    buffers = dict(net.named_buffers())
    target = {n: p.detach() * 1.1 for n, p in params.items()}
    return net, params, buffers, target, random_batch(len(MEMBERS), seed=sim_time, batch=batch)


@pytest.mark.parametrize("timing", ["reference", "chip"])
@pytest.mark.parametrize("sim_time,encoding,hidden,rows", [
    (2, "one-neuron", (64, 64), 32),  # one update: chip timing's readout sees no spike
    (3, "two-neuron", (64, 64), 32),  # chip: the first layer gets no gradient
    (5, "one-neuron", (32, 48, 17), 13),  # three hidden layers, odd widths; a batch no multiple of the row block
    (10, "two-neuron", (64, 64), 32),
    (4, "one-neuron", (150, 64), 5),  # a layer wider than one pass of register accumulators; one short block
])
def test_native_losses_and_gradients_equal_autograd_to_float_rounding(timing, sim_time, encoding, hidden, rows):
    """Against float64 autograd, the native kernel's float32 error is of the torch path's float32 size."""
    net, params, buffers, target, batch = problem(sim_time, timing, encoding, hidden, rows)
    losses, grads = native_update.td_update(net, params, target, buffers, batch, GAMMA, encoding)
    ref_losses, ref_grads = autograd_update(net, params, target, buffers, batch, encoding, torch.float64)
    f32_losses, f32_grads = autograd_update(net, params, target, buffers, batch, encoding)
    assert losses.shape == (len(MEMBERS),) and losses.min() > 0
    torch.testing.assert_close(losses.double(), ref_losses, rtol=1e-5, atol=1e-6)
    for i, (g, ref, f32) in enumerate(zip(grads, ref_grads, f32_grads)):
        assert g.shape == ref.shape
        scale = ref.abs().max().item()
        native_error = (g.double() - ref).abs().max().item()
        torch_error = (f32.double() - ref).abs().max().item()
        if scale == 0:  # chip timing at T = 2 or 3: this layer's weights get no gradient at all
            assert native_error == 0 and torch_error == 0, i
            continue
        assert native_error <= max(10 * torch_error, 1e-6 * scale), (i, native_error, torch_error, scale)
        assert native_error <= 1e-4 * scale, (i, native_error, scale)


@pytest.mark.parametrize("timing", ["reference", "chip"])
@pytest.mark.parametrize("sim_time,encoding,hidden", [(2, "one-neuron", (64, 64)), (5, "two-neuron", (32, 48, 17)),
                                                      (10, "one-neuron", (64, 64))])
def test_native_action_selection_equals_the_torch_forward(timing, sim_time, encoding, hidden):
    """Greedy actions and spike counts of every member, as the torch forward gives them, over many
    observations (actions where the two Q-values are closer than float rounding may differ)."""
    settings = DQNSettings(sim_time=sim_time, timing=timing, encoding=encoding, hidden=hidden)
    members = [DQNMember(Membrane(0.1 + 0.08 * i, 0.2 + 0.07 * i, 0.05 + 0.04 * i, sigma=0.1 * (i % 2)), seed=i)
               for i in range(12)]
    net = build_q_network(settings, members)
    tensors = {**dict(net.named_parameters()), **dict(net.named_buffers())}
    compared = same = 0
    for k in range(20):
        x = encode(torch.randn(len(members), 1, 4, generator=torch.Generator().manual_seed(k)) * 2, encoding)
        actions, spikes = native_update.greedy_actions(net, tensors, x)
        ref_actions, ref_spikes = greedy_actions(net, tensors, x, "counts")
        q, _ = q_forward(net, tensors, x)
        torch.testing.assert_close(spikes, ref_spikes, rtol=0, atol=0)
        clear = (q[:, 0, 0] - q[:, 0, 1]).abs() > 1e-4
        assert torch.equal(actions[clear], ref_actions[clear])
        compared += int(clear.sum())
        same += int((actions == ref_actions).sum())
    if timing == "chip" and sim_time == 2:  # the readout sees no spike: every Q-value is 0, both take action 0
        assert compared == 0 and same == 20 * len(members)
    else:  # the comparison covered real decisions of networks that fire
        assert compared > 150 and same >= compared and spikes.sum() > 0


def test_native_population_selects_actions_natively_and_compiles_nothing():
    pop = DQNPopulation(DQNSettings(episodes=2, compile=True), MEMBERS[:2])
    while pop.training:
        pop.step()
    assert pop.work.native and not pop.work.compiled and pop.work.compile_s is None
    assert all(r.extra["compiled"] is False and r.firing_rates[0] > 0 for r in pop.results)


def test_native_adam_steps_follow_the_torch_path():
    settings = DQNSettings(batch_size=32, sim_time=5)
    native = WorkingSet(build_q_network(settings, MEMBERS), settings, torch.device("cpu"))
    torch_settings = DQNSettings(batch_size=32, sim_time=5, native_update=False)
    torch_path = WorkingSet(build_q_network(torch_settings, MEMBERS), torch_settings, torch.device("cpu"))
    assert native.native and not torch_path.native
    for k in range(5):
        batch = random_batch(len(MEMBERS), seed=k, batch=32)
        assert native.update(batch).all() and torch_path.update(batch).all()
    moved = 0.0
    for name, p in native.params.items():
        q = torch_path.params[name]
        torch.testing.assert_close(p, q, rtol=0, atol=2e-5)
        moved = max(moved, (p - build_q_network(settings, MEMBERS).state_dict()[name]).abs().max().item())
    assert moved > 1e-3  # five Adam steps of lr 1e-3 really moved the weights


def test_a_working_sets_kernel_arguments_follow_its_weights_and_its_rows():
    """The working set builds the kernels' pointers once: Adam's in-place steps show through them,
    and dropping members (`keep`) rebuilds them over the remaining rows."""
    settings = DQNSettings(batch_size=32, sim_time=4)
    work = WorkingSet(build_q_network(settings, MEMBERS), settings, torch.device("cpu"))
    x = encode(torch.randn(len(MEMBERS), 1, 4, generator=torch.Generator().manual_seed(3)) * 2, "one-neuron")
    cached = work.native_arguments()
    for k in range(3):
        work.update(random_batch(len(MEMBERS), seed=k, batch=32))
    assert work.native_arguments() is cached  # the same pointers, three Adam steps later
    fresh = native_update.Arguments(work.net, work.params, work.buffers, work.target)
    batch = random_batch(len(MEMBERS), seed=9, batch=32)
    for a, b in zip(native_update.td_update(work.net, {}, {}, {}, batch, GAMMA, "one-neuron", args=cached)[1],
                    native_update.td_update(work.net, {}, {}, {}, batch, GAMMA, "one-neuron", args=fresh)[1]):
        assert torch.equal(a, b) and a.abs().max() > 0
    work.keep(torch.tensor([3, 1]).numpy())
    assert work.native_arguments() is not cached and work.native_arguments().members == 2
    actions, spikes = work.act(x[[3, 1]], "counts")
    expected, expected_spikes = greedy_actions(work.net, work.online(), x[[3, 1]], "counts")
    assert torch.equal(spikes, expected_spikes) and spikes.sum() > 0
    q, _ = q_forward(work.net, work.online(), x[[3, 1]])
    clear = (q[:, 0, 0] - q[:, 0, 1]).abs() > 1e-4
    assert torch.equal(actions[clear], expected[clear])
    with pytest.raises(ValueError, match="float32 and contiguous"):
        native_update.Arguments(work.net, {n: p.double() for n, p in work.params.items()}, work.buffers, in_place=True)


def test_the_native_update_is_the_default_only_where_it_applies():
    def update_of(**kw):
        pop = DQNPopulation(DQNSettings(episodes=3, **kw), MEMBERS[:2])
        while pop.training:
            pop.step()
        return pop.work.native, {r.extra["update"] for r in pop.results}

    assert update_of() == (True, {"native"})
    assert update_of(native_update=False) == (False, {"torch"})
    assert update_of(matmul_dtype="bfloat16") == (False, {"torch"})
    assert native_update.applies(build_q_network(DQNSettings(network="ann"), [DQNMember(None, 0)]), "cpu") is False
    assert native_update.applies(build_q_network(DQNSettings(), MEMBERS[:1]), "cuda") is False


def test_an_action_outside_the_outputs_is_refused():
    net, params, buffers, target, batch = problem(3, "reference", "one-neuron")
    batch["action"][1, 5] = 2  # CartPole has actions 0 and 1
    with pytest.raises(ValueError, match="action index"):
        native_update.td_update(net, params, target, buffers, batch, GAMMA, "one-neuron")


def test_no_cxx_compiler_trains_on_the_torch_path_after_one_notice(tmp_path):
    script = textwrap.dedent("""
        from snnsweep.agents.dqn import DQNMember, DQNSettings, train_population
        from snnsweep.snn import Membrane
        members = [DQNMember(Membrane(0.5, 0.5, 0.2), s) for s in (0, 1)]
        results = train_population(DQNSettings(episodes=3), members)
        results += train_population(DQNSettings(episodes=2), members)  # a second population: no second notice
        print("RESULT", [(r.status, r.extra["update"], len(r.episode_returns)) for r in results])
    """)
    env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": str(tmp_path / "cache"), "CXX": "/nonexistent/c++"}
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "RESULT " + str([("completed", "torch", 3)] * 2 + [("completed", "torch", 2)] * 2) in proc.stdout
    notices = [line for line in proc.stderr.splitlines() if line.startswith("notice:")]
    assert len(notices) == 1, proc.stderr[-2000:]
    assert "native update cannot run" in notices[0] and "/nonexistent/c++" in notices[0]
    assert not list((tmp_path / "cache").rglob("*.so"))  # nothing half-built is left to load


def test_the_build_is_cached_per_source_and_reused(tmp_path):
    """A second process (a Ray worker, a resumed sweep) loads the built library instead of compiling."""
    script = "from snnsweep.agents import native_update as n; n.library(); print('BUILT', n.built_now())"
    env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": str(tmp_path / "cache")}
    runs = [subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, env=env)
            for _ in range(2)]
    assert [r.returncode for r in runs] == [0, 0], runs[0].stderr[-2000:]
    assert "BUILT True" in runs[0].stdout and "BUILT False" in runs[1].stdout
    assert len(list((tmp_path / "cache" / "native").glob("spiking_td-*.so"))) == 1


def test_a_spec_selects_the_torch_path_and_a_bad_value_is_one_clear_error():
    path = find_spec("cartpole", "grid")
    text = path.read_text()
    off = parse_spec(text.replace("[agent]", "[agent]\nnative_update = false\n#", 1), str(path), "smoke")
    plans = expand(off)
    pop = split_populations(off, plans, list(range(len(plans))), workers=1)[0]
    assert pop.settings.native_update is False and load_spec(path, "smoke").spec_hash != off.spec_hash
    with pytest.raises(UserError, match=r"native_update: expected bool"):
        parse_spec(text.replace("[agent]", "[agent]\nnative_update = \"no\"\n#", 1), str(path), "smoke")


def test_a_diverged_member_reads_unhealthy_as_on_the_torch_path():
    """Weights blown up by a huge learning rate: the float32 loss overflows to inf on both paths."""
    net, params, buffers, target, batch = problem(3, "reference", "one-neuron")
    params = {n: p.detach() * (1e19 if n.startswith("weights.2") else 1.0) for n, p in params.items()}
    params["weights.2"][1:] = params["weights.2"][1:] / 1e19  # only member 0 diverged
    losses, _ = native_update.td_update(net, params, target, buffers, batch, GAMMA, "one-neuron")
    ref, _ = autograd_update(net, params, target, buffers, batch, "one-neuron")
    assert losses.isfinite().tolist() == ref.isfinite().tolist() == [False, True, True, True]
