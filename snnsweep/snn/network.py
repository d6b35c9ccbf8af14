"""A population of P feed-forward spiking networks with identical shapes, simulated together.

Arithmetic (the published code's, see docs/ARCHITECTURE.md): T simulation steps give T-1
updates; the first hidden layer receives the weighted observation as a constant current
(alpha = 0 there); in `reference` timing a spike reaches the next layer in the same update, in
`chip` timing one update later (the synaptic delay of neuromorphic hardware); hidden neurons
hard-reset to 0; the readout layer never spikes and its membrane after the last update is the
output (taken in closed form: one product of the gain-weighted spikes, `readout_gains`).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from torch import nn

from snnsweep.params import PARAMETERS, TIMINGS
from snnsweep.snn.membrane import Membrane, stack_layers
from snnsweep.snn.neurons import lif_update, readout_gains

READOUTS = ("leaky", "integrate")  # leaky: member's alpha/beta (DQN); integrate: alpha 0, beta 1 (TD3)
RECORDINGS = (None, "counts", "raster")


@dataclass
class SpikeRecord:
    """Spikes of each hidden layer during one forward pass."""

    counts: list[torch.Tensor] = field(default_factory=list)  # per layer [P, B]: spikes summed over neurons and updates
    raster: list[torch.Tensor] | None = None  # per layer [U, P, B, N] (U = T - 1 updates), with record="raster"
    widths: list[int] = field(default_factory=list)
    sim_time: int = 0

    def firing_rates(self) -> torch.Tensor:
        """[P, layers]: spikes per neuron per simulation step, averaged over the batch.

        The denominator counts all T simulation steps of an inference, as the paper's Table 4
        does (400 neurons x 5,000 steps for 1,000 environment steps at T = 5).
        """
        rates = [c.float().mean(dim=1) / (w * self.sim_time) for c, w in zip(self.counts, self.widths)]
        return torch.stack(rates, dim=1)


def member_generators(seeds: Sequence[int]) -> list[torch.Generator]:
    return [torch.Generator().manual_seed(int(s)) for s in seeds]


def init_weights(
    sizes: Sequence[int], generators: Sequence[torch.Generator], weight_scale: float
) -> list[torch.Tensor]:
    """W_l ~ N(0, (weight_scale / sqrt(fan_in))^2) per member, drawn layer by layer from its own stream."""
    per_member = [
        [torch.randn(n_in, n_out, generator=g) * (weight_scale / n_in**0.5) for n_in, n_out in zip(sizes[:-1], sizes[1:])]
        for g in generators
    ]
    return [torch.stack([pm[li] for pm in per_member]) for li in range(len(sizes) - 1)]


class SpikingNetwork(nn.Module):
    """P spiking networks of sizes [in, H1, ..., out]; parameters carry the leading member axis."""

    def __init__(
        self,
        sizes: Sequence[int],
        membranes: Sequence[Membrane],
        seeds: Sequence[int],
        sim_time: int,
        timing: str = "reference",
        readout: str = "leaky",
        weight_scale: float = 1.0,
        matmul_dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        if len(sizes) < 3:
            raise ValueError("a spiking network needs at least one hidden layer")
        PARAMETERS["sim_time"].require(sim_time, "simulation time")
        if timing not in TIMINGS:
            raise ValueError(f"unknown timing {timing!r}; expected one of {', '.join(TIMINGS)}")
        if readout not in READOUTS:
            raise ValueError(f"unknown readout {readout!r}; expected one of {', '.join(READOUTS)}")
        if len(membranes) != len(seeds):
            raise ValueError("one membrane and one seed per member")
        self.sizes = list(sizes)
        self.sim_time = int(sim_time)
        self.timing = timing
        self.readout = readout
        self.matmul_dtype = matmul_dtype
        self.num_members = len(seeds)
        gens = member_generators(seeds)
        self.weights = nn.ParameterList(nn.Parameter(w) for w in init_weights(sizes, gens, weight_scale))
        hidden = self.sizes[1:-1]
        for li, (a, b, th) in enumerate(stack_layers(membranes, hidden, gens)):
            self.register_buffer(f"alpha_{li}", a)
            self.register_buffer(f"beta_{li}", b)
            self.register_buffer(f"theta_{li}", th)
        if readout == "leaky":
            ra = torch.tensor([m.alpha for m in membranes], dtype=torch.float32).view(-1, 1, 1)
            rb = torch.tensor([m.beta for m in membranes], dtype=torch.float32).view(-1, 1, 1)
        else:
            ra = torch.zeros(self.num_members, 1, 1)
            rb = torch.ones(self.num_members, 1, 1)
        self.register_buffer("readout_alpha", ra)
        self.register_buffer("readout_beta", rb)

    @property
    def hidden_widths(self) -> list[int]:
        return self.sizes[1:-1]

    def membrane_of(self, layer: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(alpha, beta, theta) of hidden layer `layer`, each [P, 1, N]."""
        return getattr(self, f"alpha_{layer}"), getattr(self, f"beta_{layer}"), getattr(self, f"theta_{layer}")

    def _matmul(self, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """x @ w in w's dtype (the forward casts the weights once per inference), returned in x's dtype."""
        return torch.bmm(x.to(w.dtype), w).to(x.dtype)

    def forward(self, x: torch.Tensor, record: str | None = None) -> tuple[torch.Tensor, SpikeRecord | None]:
        """x: encoded observations [P, B, in] -> (readout membrane [P, B, out], spikes or None)."""
        if record not in RECORDINGS:
            raise ValueError(f"unknown recording {record!r}")
        n_hidden = len(self.sizes) - 2
        P, B = x.shape[0], x.shape[1]
        syn = [x.new_zeros(P, B, n) for n in self.sizes[1:-1]]
        mem = list(syn)
        spikes: list[torch.Tensor] = list(syn)
        # cast the weights once per inference, not once per update (a cast costs as much as a bf16 matmul)
        weights = [w if self.matmul_dtype is None else w.to(self.matmul_dtype) for w in self.weights]
        injected = self._matmul(x, weights[0])  # constant current: computed once per inference
        counts = [x.new_zeros(P, B) for _ in range(n_hidden)] if record else None
        raster: list[list[torch.Tensor]] | None = [[] for _ in range(n_hidden)] if record == "raster" else None
        chip = self.timing == "chip"
        # the readout is linear: sum its inputs, each update's spikes weighted by their gain into the
        # last membrane, and take one product per inference instead of one narrow product per update
        gains = readout_gains(self.readout_alpha, self.readout_beta, self.sim_time - 1)
        readout_input = x.new_zeros(P, B, self.sizes[-2])
        for gain in gains:
            # chip timing: every layer sees the spikes its source emitted in the previous update
            sources = list(spikes) if chip else spikes
            for li in range(n_hidden):
                alpha, beta, theta = self.membrane_of(li)
                if li == 0:
                    s, m, spk = lif_update(None, mem[0], injected, None, beta, theta)
                else:
                    current = self._matmul(sources[li - 1], weights[li])
                    s, m, spk = lif_update(syn[li], mem[li], current, alpha, beta, theta)
                syn[li], mem[li], spikes[li] = s, m, spk
                if counts is not None:
                    counts[li] = counts[li] + spk.sum(dim=-1)
                if raster is not None:
                    raster[li].append(spk.detach())
            readout_input = readout_input + gain * sources[-1]
        # float32 product: the gain-weighted sum is not binary, so a bf16 operand would round it
        # (the weight keeps its matmul-dtype rounding, as every other product's does)
        readout = self._matmul(readout_input, weights[-1].to(readout_input.dtype))
        if counts is None:
            return readout, None
        rec = SpikeRecord(
            counts=[c.detach() for c in counts],
            raster=[torch.stack(r) for r in raster] if raster is not None else None,
            widths=self.hidden_widths,
            sim_time=self.sim_time,
        )
        return readout, rec
