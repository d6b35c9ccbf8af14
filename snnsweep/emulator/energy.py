"""Energy per inference, ESTIMATED from published per-operation figures: the one table of them.

Every number this module returns is an estimate built from the figures below, never a
measurement. Loihi figures are pre-silicon (Davies et al., "Loihi: A Neuromorphic Manycore
Processor with On-Chip Learning", IEEE Micro 38(1), 2018, Table 2); the ANN figures are 45 nm
arithmetic energies (Horowitz, "Computing's energy problem", ISSCC 2014). A "3.5" printed beside
the 23.6 pJ in Davies' table is a time in ns, not an energy.

Counting rules (ours; the figures don't fix them):
- synaptic operation: one spike delivered through one non-zero synapse (23.6 pJ);
- neuron update: every neuron of every layer (readout included) at every time step; "active"
  (81 pJ) when the neuron spikes in that step, "inactive" (52 pJ) otherwise;
- spike routing: every spike costs one within-tile hop (1.7 pJ); a small network is assumed to
  fit in one tile, so no tile-to-tile hops are counted;
- host: the first layer's weighted observation x W_0 is computed once per inference as fp32
  MACs (it becomes the chip's bias), reported separately and included in `total_pj`;
- ANN: the same-sized ANN (layers [in, H1, ..., out]) costs one fp32 MAC per weight.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class EnergyFigure:
    picojoules: float
    source: str


ENERGY_TABLE: dict[str, EnergyFigure] = {
    "loihi_synaptic_op": EnergyFigure(23.6, "Davies et al. 2018, Table 2: synaptic spike op (>= 23.6 pJ, pre-silicon)"),
    "loihi_neuron_update_inactive": EnergyFigure(52.0, "Davies et al. 2018, Table 2: neuron update, inactive"),
    "loihi_neuron_update_active": EnergyFigure(81.0, "Davies et al. 2018, Table 2: neuron update, active"),
    "loihi_spike_within_tile": EnergyFigure(1.7, "Davies et al. 2018, Table 2: within-tile spike energy"),
    "loihi_tile_hop_ew": EnergyFigure(3.0, "Davies et al. 2018, Table 2: E-W tile hop (not counted: one tile)"),
    "loihi_tile_hop_ns": EnergyFigure(4.0, "Davies et al. 2018, Table 2: N-S tile hop (not counted: one tile)"),
    "fp32_mult": EnergyFigure(3.7, "Horowitz 2014, 45 nm"),
    "fp32_add": EnergyFigure(0.9, "Horowitz 2014, 45 nm"),
    "fp32_mac": EnergyFigure(4.6, "Horowitz 2014, 45 nm: fp32 multiply 3.7 + add 0.9"),
    "int8_mult": EnergyFigure(0.2, "Horowitz 2014, 45 nm"),
    "int8_add": EnergyFigure(0.03, "Horowitz 2014, 45 nm"),
}


def pj(name: str) -> float:
    return ENERGY_TABLE[name].picojoules


def ann_macs(sizes: Sequence[int]) -> int:
    """Multiply-accumulates of one forward pass of a dense ANN with these layer widths."""
    return int(sum(a * b for a, b in zip(sizes[:-1], sizes[1:])))


def chip_energy_pj(synaptic_ops: float, spikes: float, neuron_updates: float, host_macs: float) -> dict[str, float]:
    """Estimated energy of one emulated inference (pJ), by component; `spikes` are the active updates."""
    inactive = neuron_updates - spikes
    parts = {
        "synaptic_pj": synaptic_ops * pj("loihi_synaptic_op"),
        "neuron_pj": spikes * pj("loihi_neuron_update_active") + inactive * pj("loihi_neuron_update_inactive"),
        "routing_pj": spikes * pj("loihi_spike_within_tile"),
        "host_input_pj": host_macs * pj("fp32_mac"),
    }
    parts["chip_pj"] = parts["synaptic_pj"] + parts["neuron_pj"] + parts["routing_pj"]
    parts["total_pj"] = parts["chip_pj"] + parts["host_input_pj"]
    return parts


def ann_energy_pj(sizes: Sequence[int]) -> float:
    """Estimated energy of one fp32 forward pass of the same-sized ANN (pJ)."""
    return ann_macs(sizes) * pj("fp32_mac")
