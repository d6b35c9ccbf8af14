"""Spiking networks: the LIF neuron, input encodings, membrane parameters, population networks."""
from snnsweep.snn.encoding import ENCODINGS, encode, encoded_size
from snnsweep.snn.membrane import Membrane
from snnsweep.snn.network import READOUTS, TIMINGS, SpikeRecord, SpikingNetwork
from snnsweep.snn.neurons import SURROGATE_SCALE, lif_update, spike_fn

__all__ = [
    "ENCODINGS", "READOUTS", "SURROGATE_SCALE", "TIMINGS", "Membrane", "SpikeRecord",
    "SpikingNetwork", "encode", "encoded_size", "lif_update", "spike_fn",
]
