"""The spiking network against hand-computed values: LIF arithmetic in both timings, surrogate, encodings, membranes."""
from __future__ import annotations

import pytest
import torch

from snnsweep.snn import Membrane, SpikingNetwork, encode, encoded_size, spike_fn
from snnsweep.snn.membrane import draw_layer
from snnsweep.snn.neurons import readout_gains

# A [2, 2, 2, 1] network, T = 4 (three updates), alpha = beta = theta = 0.5, input x = (1, 0.5).
W1 = [[0.6, 0.1], [0.2, -0.4]]  # injected current x W1 = (0.7, -0.1)
W2 = [[1.0, 0.3], [0.5, 0.8]]
W3 = [[1.0], [-2.0]]

# Worked by hand from the equations in docs/ARCHITECTURE.md (reference timing):
#  t=1  mem1 = (0.7, -0.1)   -> s1 = (1, 0), mem1 = (0, -0.1)
#       syn2 = (1.0, 0.3), mem2 = (1.0, 0.3)  -> s2 = (1, 0)
#       syn3 = 1.0, mem3 = 1.0
#  t=2  mem1 = (0.7, -0.15)  -> s1 = (1, 0)
#       syn2 = 0.5 (1.0, 0.3) + (1.0, 0.3) = (1.5, 0.45), mem2 = 0.5 (0, 0.3) + syn2 = (1.5, 0.6) -> s2 = (1, 1)
#       syn3 = 0.5 * 1.0 + (1 - 2) = -0.5, mem3 = 0.5 * 1.0 - 0.5 = 0.0
#  t=3  mem1 = (0.7, -0.175) -> s1 = (1, 0)
#       syn2 = 0.5 (1.5, 0.45) + (1.0, 0.3) = (1.75, 0.525), mem2 = syn2 -> s2 = (1, 1)
#       syn3 = 0.5 * -0.5 - 1 = -1.25, mem3 = 0.5 * 0.0 - 1.25 = -1.25
REFERENCE = {"q": -1.25, "s1": [[1, 0], [1, 0], [1, 0]], "s2": [[1, 0], [1, 1], [1, 1]]}
# chip timing: layer l at update t sees layer l-1's spikes of update t-1 (zeros at t=1):
#  t=1  s1 = (1, 0); layer 2 and readout see zeros: s2 = (0, 0), mem3 = 0
#  t=2  s1 = (1, 0); syn2 = (1.0, 0.3), mem2 = (1.0, 0.3) -> s2 = (1, 0); readout sees s2(t=1) = 0: mem3 = 0
#  t=3  s1 = (1, 0); syn2 = (1.5, 0.45), mem2 = 0.5 (0, 0.3) + syn2 = (1.5, 0.6) -> s2 = (1, 1)
#       readout sees s2(t=2) = (1, 0): syn3 = 1.0, mem3 = 1.0
CHIP = {"q": 1.0, "s1": [[1, 0], [1, 0], [1, 0]], "s2": [[0, 0], [1, 0], [1, 1]]}


def hand_network(timing: str) -> SpikingNetwork:
    net = SpikingNetwork([2, 2, 2, 1], [Membrane(0.5, 0.5, 0.5)], [0], sim_time=4, timing=timing)
    with torch.no_grad():
        for w, values in zip(net.weights, (W1, W2, W3)):
            w.copy_(torch.tensor(values).unsqueeze(0))
    return net


@pytest.mark.parametrize("timing,expected", [("reference", REFERENCE), ("chip", CHIP)])
def test_layer_matches_hand_computation(timing, expected):
    net = hand_network(timing)
    q, rec = net(torch.tensor([[[1.0, 0.5]]]), record="raster")
    assert q.shape == (1, 1, 1)
    assert q.item() == pytest.approx(expected["q"], abs=1e-6)
    assert rec.raster[0][:, 0, 0].tolist() == expected["s1"]
    assert rec.raster[1][:, 0, 0].tolist() == expected["s2"]
    assert rec.counts[0].item() == sum(map(sum, expected["s1"]))
    assert rec.counts[1].item() == sum(map(sum, expected["s2"]))
    # firing rate counts all T = 4 simulation steps of the 2 neurons
    assert rec.firing_rates()[0, 1].item() == pytest.approx(sum(map(sum, expected["s2"])) / (2 * 4))


def test_recording_off_gives_same_output():
    net = hand_network("reference")
    q, rec = net(torch.tensor([[[1.0, 0.5]]]))
    assert rec is None and q.item() == pytest.approx(REFERENCE["q"], abs=1e-6)


@pytest.mark.parametrize("alpha,beta", [(0.0, 1.0), (0.5, 0.5), (0.9, 0.2), (1.0, 1.0), (0.0, 0.0)])
def test_readout_gains_equal_the_step_by_step_readout(alpha, beta):
    U = 6
    currents = torch.randn(U, 3, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    syn = mem = torch.zeros(3, dtype=torch.float64)
    for current in currents:
        syn = alpha * syn + current
        mem = beta * mem + syn
    gains = readout_gains(torch.tensor(alpha, dtype=torch.float64), torch.tensor(beta, dtype=torch.float64), U)
    closed = sum(g * c for g, c in zip(gains, currents))
    torch.testing.assert_close(closed, mem, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("timing", ["reference", "chip"])
@pytest.mark.parametrize("readout", ["leaky", "integrate"])
def test_network_readout_equals_the_recursion_over_its_recorded_spikes(timing, readout):
    """Per-member alpha/beta, both timings: the closed-form readout against syn/mem stepped over the
    last hidden layer's recorded spikes (what reaches the readout in each update)."""
    mems = [Membrane(0.3, 0.8, 0.2), Membrane(0.9, 0.4, 0.1), Membrane(0.6, 0.6, 0.3)]
    net = SpikingNetwork([4, 16, 12, 3], mems, [0, 1, 2], sim_time=7, timing=timing, readout=readout)
    x = torch.rand(3, 5, 4, generator=torch.Generator().manual_seed(1)) * 2
    q, rec = net(x, record="raster")
    spikes = rec.raster[-1]  # [U, P, B, 12]
    assert 0 < spikes.mean() < 1
    seen = torch.cat([torch.zeros_like(spikes[:1]), spikes[:-1]]) if timing == "chip" else spikes
    syn = mem = torch.zeros_like(q)
    for s in seen:
        syn = net.readout_alpha * syn + torch.bmm(s, net.weights[-1].detach())
        mem = net.readout_beta * mem + syn
    torch.testing.assert_close(q.detach(), mem, rtol=1e-5, atol=1e-6)


def test_surrogate_gradient_is_superspike():
    x = torch.tensor([-0.3, -0.01, 0.0, 0.002, 0.05, 1.0], dtype=torch.float64, requires_grad=True)
    s = spike_fn(x)
    assert s.tolist() == [0.0, 0.0, 0.0, 1.0, 1.0, 1.0]
    s.backward(torch.ones_like(x))
    expected = 1.0 / (100.0 * x.detach().abs() + 1.0) ** 2
    torch.testing.assert_close(x.grad, expected, rtol=1e-12, atol=0)


def test_two_neuron_encoding_splits_signs():
    obs = torch.tensor([[1.5, -2.0, 0.0, 0.25]])
    assert encode(obs, "two-neuron").tolist() == [[1.5, 0.0, 0.0, 2.0, 0.0, 0.0, 0.25, 0.0]]
    assert encode(obs, "one-neuron") is obs
    assert encoded_size(4, "two-neuron") == 8 and encoded_size(4, "one-neuron") == 4
    with pytest.raises(ValueError, match="unknown encoding"):
        encode(obs, "three-neuron")


def test_randomised_membranes_mean_std_and_clipping():
    n = 40_000
    g = torch.Generator().manual_seed(1)
    alpha, beta, theta = draw_layer(Membrane(0.5, 0.95, 0.2, sigma=0.1), n, g)
    assert alpha.mean().item() == pytest.approx(0.5, abs=0.002)
    assert alpha.std().item() == pytest.approx(0.05, rel=0.03)
    # beta ~ N(0.95, 0.095^2) clipped to 1: P(z > 0.526) = 0.30 of the neurons sit at exactly 1
    assert beta.max().item() == 1.0
    assert (beta == 1.0).float().mean().item() == pytest.approx(0.2994, abs=0.01)
    assert theta.mean().item() == pytest.approx(0.2, abs=0.001)
    # a wide draw of the threshold: N(0.2, 0.4^2) clipped at 0 puts P(z < -0.5) = 0.31 at exactly 0
    _, _, wide = draw_layer(Membrane(0.5, 0.5, 0.2, sigma=2.0), n, torch.Generator().manual_seed(2))
    assert wide.min().item() == 0.0
    assert (wide == 0.0).float().mean().item() == pytest.approx(0.3085, abs=0.01)
    # sigma = 0: every neuron gets the mean
    a0, b0, t0 = draw_layer(Membrane(0.3, 0.7, 0.4), 10, torch.Generator().manual_seed(3))
    assert a0.unique().tolist() == pytest.approx([0.3]) and t0.unique().tolist() == pytest.approx([0.4])


def test_randomised_membranes_per_member_and_readout_fixed():
    mem = Membrane(0.5, 0.5, 0.2, sigma=0.1)
    net = SpikingNetwork([4, 64, 64, 2], [mem, mem], [10, 11], sim_time=3)
    a0 = net.alpha_0
    assert a0.shape == (2, 1, 64)
    assert not torch.equal(a0[0], a0[1])  # each member draws from its own seed
    assert net.readout_alpha.flatten().tolist() == [0.5, 0.5]  # the readout keeps the fixed values
    again = SpikingNetwork([4, 64, 64, 2], [mem], [11], sim_time=3)
    torch.testing.assert_close(again.alpha_0[0], a0[1], rtol=0, atol=0)  # a member's draw does not depend on the population
    torch.testing.assert_close(again.weights[1][0], net.weights[1][1], rtol=0, atol=0)
