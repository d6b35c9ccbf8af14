"""The native environment step changes no number of the numpy step, and FusedAdam none of torch's Adam."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from snnsweep.agents.common import load_state_dict_bytes
from snnsweep.agents.dqn import DQNMember, DQNPopulation, DQNSettings, FusedAdam
from snnsweep.agents.native_step import NativeStep
from snnsweep.snn import Membrane

MEMBERS = [DQNMember(Membrane(0.5, 0.5, 0.2), seed=3), DQNMember(Membrane(0.8, 0.3, 0.5), seed=11),
           DQNMember(Membrane(0.5, 0.6, 0.3, sigma=0.1), seed=12)]


def run(settings: DQNSettings, native: bool, time_limit: int | None) -> DQNPopulation:
    pop = DQNPopulation(settings, MEMBERS)
    assert pop.native_step is not None  # the default here: a CPU population with the library built
    if time_limit:  # episodes that reach the limit while the members still play badly
        pop.env.max_steps = time_limit
        pop.native_step = NativeStep(pop)
    if not native:
        pop.native_step = None  # the numpy path, the reference
    while pop.training:
        pop.step()
    return pop


@pytest.mark.parametrize("settings,time_limit", [
    (DQNSettings(episodes=40, sim_time=3), None),
    # the published code's episode ends and starts, the two-neuron encoding, the chip's timing, v1's limit
    (DQNSettings(episodes=50, sim_time=5, encoding="two-neuron", timing="chip", truncation_as_terminal=True,
                 fixed_start=True, env_id="CartPole-v1"), 15),
    (DQNSettings(episodes=40, network="ann"), None),
], ids=["snn", "published-resets-two-neuron-chip-time-limit", "ann"])
def test_the_native_step_changes_no_number_of_the_numpy_step(settings, time_limit):
    native, numpy_path = run(settings, True, time_limit), run(settings, False, time_limit)
    # members finished at different steps (the working set shrank), and learned on the way
    assert min(native.updates) > 100 and len({r.env_steps for r in native.results}) > 1
    assert native.returns == numpy_path.returns
    assert torch.equal(native.replay.data, numpy_path.replay.data)
    for name in ("epsilon", "episode_return", "spike_totals", "obs"):
        np.testing.assert_array_equal(getattr(native, name), getattr(numpy_path, name), err_msg=name)
    np.testing.assert_array_equal(native.env.state, numpy_path.env.state)
    np.testing.assert_array_equal(native.env.elapsed, numpy_path.env.elapsed)
    np.testing.assert_array_equal(native.replay.position, numpy_path.replay.position)
    for a, b in zip(native.results, numpy_path.results, strict=True):
        assert a.status == b.status == "completed" and a.env_steps == b.env_steps
        final, reference = load_state_dict_bytes(a.checkpoint), load_state_dict_bytes(b.checkpoint)
        assert final.keys() == reference.keys()
        assert all(torch.equal(final[k], reference[k]) for k in final)  # the final weights, bit for bit
    if settings.network == "snn":
        assert native.spike_totals.sum() > 0
    if time_limit:  # transitions stored as terminal at the time limit, as the published code stores them
        lengths = np.concatenate([np.asarray(r) for r in native.returns])
        assert (lengths == time_limit).sum() > 10 and native.replay.terminated.sum() > (lengths < time_limit).sum()


def test_fused_steps_equal_torch_adam_bit_for_bit():
    g = torch.Generator().manual_seed(0)
    shapes = [(3, 4, 64), (3, 64, 64), (3, 64, 2)]
    ours = [torch.randn(*s, generator=g).requires_grad_(True) for s in shapes]
    theirs = [p.detach().clone().requires_grad_(True) for p in ours]
    fused, reference = FusedAdam(ours, 1e-3), torch.optim.Adam(theirs, lr=1e-3, fused=True)
    for k in range(6):
        grads = [torch.randn(*s, generator=g) * (k + 1) for s in shapes]
        for p, q, grad in zip(ours, theirs, grads):
            p.grad, q.grad = grad.clone(), grad.clone()
        if k == 3:  # a parameter the loss did not reach: skipped, as torch.optim skips it
            ours[2].grad = theirs[2].grad = None
        fused.fused_step()
        reference.step()
        assert fused._direct is not None or k == 0  # the first step goes through torch.optim, the rest do not
        for p, q in zip(ours, theirs):
            assert torch.equal(p, q)
            for key in ("exp_avg", "exp_avg_sq", "step"):
                assert torch.equal(fused.state[p][key], reference.state[q][key]), key


def test_a_population_without_the_library_steps_in_numpy(monkeypatch):
    from snnsweep.agents import native_update

    monkeypatch.setattr(native_update, "unavailable_reason", lambda: "no compiler (test)")
    pop = DQNPopulation(dataclasses.replace(DQNSettings(episodes=2), native_update=True), MEMBERS[:1])
    assert pop.native_step is None and pop.work.native is False
    while pop.training:
        pop.step()
    assert pop.results[0].status == "completed"
