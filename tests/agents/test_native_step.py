"""FusedAdam changes no number of torch's Adam, and a population whose native library cannot build steps
in numpy (the native step's numbers: tests/agents/test_dqn_backends.py)."""
from __future__ import annotations

import dataclasses

import torch

from snnsweep.agents.dqn import DQNPopulation, DQNSettings, FusedAdam
from support.dqn_inputs import THREE_MEMBERS

MEMBERS = THREE_MEMBERS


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
    assert pop.backends.record() == {"action_selection": "torch", "update": "torch", "env_step": "torch"}
    while pop.training:
        pop.step()
    assert pop.results[0].status == "completed"
