"""The native DQN kernels around their numbers (which tests/agents/test_dqn_backends.py holds to the
reference): the default where they apply, recorded per part, kernel arguments that follow the
working set, refused input, the build cache, and the torch path after one notice where they cannot build."""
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
    losses_and_gradients,
    q_forward,
)
from snnsweep.errors import UserError
from snnsweep.snn import encode
from snnsweep.spec import find_spec, load_spec, parse_spec
from snnsweep.sweep.grid import expand
from snnsweep.sweep.populations import split_populations
from support.dqn_inputs import random_batch, varied_members

GAMMA = 0.99
MEMBERS = varied_members(4)


def problem(sim_time, timing, encoding, hidden=(64, 64), batch=32):
    settings = DQNSettings(sim_time=sim_time, timing=timing, encoding=encoding, hidden=hidden)
    net = build_q_network(settings, MEMBERS)
    params = dict(net.named_parameters())
    buffers = dict(net.named_buffers())
    target = {n: p.detach() * 1.1 for n, p in params.items()}
    return net, params, buffers, target, random_batch(len(MEMBERS), seed=sim_time, batch=batch)


def test_native_population_selects_actions_natively_and_compiles_nothing():
    pop = DQNPopulation(DQNSettings(episodes=2, compile=True), MEMBERS[:2])
    while pop.training:
        pop.step()
    assert pop.backends.record() == {"action_selection": "native", "update": "native", "env_step": "native"}
    assert not pop.work.compiled and pop.work.compile_s is None
    assert all(r.extra["compiled"] is False and r.firing_rates[0] > 0 for r in pop.results)


def test_a_working_sets_kernel_arguments_follow_its_weights_and_its_rows():
    """The working set builds the kernels' pointers once: Adam's in-place steps show through them,
    and dropping members (`keep`) rebuilds them over the remaining rows."""
    settings = DQNSettings(batch_size=32, sim_time=4)
    work = WorkingSet(build_q_network(settings, MEMBERS), settings, torch.device("cpu"))
    x = encode(torch.randn(len(MEMBERS), 1, 4, generator=torch.Generator().manual_seed(3)) * 2, "one-neuron")
    native = work.backends.update
    cached = native.arguments(work)
    for k in range(3):
        work.update(random_batch(len(MEMBERS), seed=k, batch=32))
    assert native.arguments(work) is cached  # the same pointers, three Adam steps later
    fresh = native_update.Arguments(work.net, work.params, work.buffers, work.target)
    batch = random_batch(len(MEMBERS), seed=9, batch=32)
    for a, b in zip(native_update.td_update(work.net, {}, {}, {}, batch, GAMMA, "one-neuron", args=cached)[1],
                    native_update.td_update(work.net, {}, {}, {}, batch, GAMMA, "one-neuron", args=fresh)[1]):
        assert torch.equal(a, b) and a.abs().max() > 0
    work.keep(torch.tensor([3, 1]).numpy())
    assert native.arguments(work) is not cached and native.arguments(work).members == 2
    actions, spikes = work.act(x[[3, 1]], "counts")
    expected, expected_spikes = greedy_actions(work.net, work.online(), x[[3, 1]], "counts")
    assert torch.equal(spikes, expected_spikes) and spikes.sum() > 0
    q, _ = q_forward(work.net, work.online(), x[[3, 1]])
    clear = (q[:, 0, 0] - q[:, 0, 1]).abs() > 1e-4
    assert torch.equal(actions[clear], expected[clear])
    with pytest.raises(ValueError, match="float32 and contiguous"):
        native_update.Arguments(work.net, {n: p.double() for n, p in work.params.items()}, work.buffers, in_place=True)


def test_the_native_kernels_are_the_default_only_where_they_apply_and_every_part_is_recorded():
    def parts_of(**kw):
        pop = DQNPopulation(DQNSettings(episodes=3, **kw), MEMBERS[:2] if kw.get("network") != "ann" else
                            [DQNMember(None, 0), DQNMember(None, 1)])
        while pop.training:
            pop.step()
        recorded = {(r.extra["action_selection"], r.extra["update"], r.extra["env_step"]) for r in pop.results}
        assert len(recorded) == 1 and recorded == {tuple(pop.backends.record().values())}
        return recorded.pop()

    assert parts_of() == ("native", "native", "native")
    assert parts_of(native_update=False) == ("torch", "torch", "torch")
    # bf16 and the ANN: the update on torch, CartPole's step still native
    assert parts_of(matmul_dtype="bfloat16") == ("torch", "torch", "native")
    assert parts_of(network="ann") == ("torch", "torch", "native")
    assert native_update.applies(build_q_network(DQNSettings(network="ann"), [DQNMember(None, 0)]), "cpu") is False
    assert native_update.applies(build_q_network(DQNSettings(), MEMBERS[:1]), "cuda") is False


def test_an_action_outside_the_outputs_is_refused():
    net, params, buffers, target, batch = problem(3, "reference", "one-neuron")
    batch["action"][1, 5] = 2  # CartPole has actions 0 and 1
    with pytest.raises(ValueError, match="action index"):
        native_update.td_update(net, params, target, buffers, batch, GAMMA, "one-neuron")


def test_no_cxx_compiler_trains_on_the_torch_path_after_one_notice(tmp_path):
    """Every part on torch, spiking or ANN, after one notice for the whole process."""
    script = textwrap.dedent("""
        from snnsweep.agents.dqn import DQNMember, DQNSettings, train_population
        from snnsweep.snn import Membrane
        members = [DQNMember(Membrane(0.5, 0.5, 0.2), s) for s in (0, 1)]
        results = train_population(DQNSettings(episodes=3), members)
        results += train_population(DQNSettings(episodes=2), members)  # a second population: no second notice
        results += train_population(DQNSettings(episodes=2, network="ann"), [DQNMember(None, 0)])
        print("RESULT", [(r.status, r.extra["action_selection"], r.extra["update"], r.extra["env_step"],
                          len(r.episode_returns)) for r in results])
    """)
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path / "cache"), "CXX": "/nonexistent/c++"}
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    torch_path = ("completed", "torch", "torch", "torch")
    assert "RESULT " + str([(*torch_path, 3)] * 2 + [(*torch_path, 2)] * 3) in proc.stdout
    notices = [line for line in proc.stderr.splitlines() if line.startswith("notice:")]
    assert len(notices) == 1, proc.stderr[-2000:]
    assert "native kernels cannot run" in notices[0] and "/nonexistent/c++" in notices[0]
    assert not list((tmp_path / "cache").rglob("*.so"))  # nothing half-built is left to load


def test_the_build_is_cached_per_source_and_reused(tmp_path):
    """A second process (a Ray worker, a resumed sweep) loads the built library instead of compiling."""
    script = "from snnsweep.agents import native_update as n; n.library(); print('BUILT', n.built_now())"
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path / "cache")}  # a per-user folder of its own: a first build
    runs = [subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, env=env)
            for _ in range(2)]
    assert [r.returncode for r in runs] == [0, 0], runs[0].stderr[-2000:]
    assert "BUILT True" in runs[0].stdout and "BUILT False" in runs[1].stdout
    assert len(list((tmp_path / "cache" / "snnsweep" / "native").glob("spiking_td-*.so"))) == 1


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
    ref, _ = losses_and_gradients(net, params, buffers, target, batch, GAMMA, "one-neuron")
    assert losses.isfinite().tolist() == ref.isfinite().tolist() == [False, True, True, True]
