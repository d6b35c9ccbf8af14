"""Fixed-point neuromorphic emulator: float -> integer conversion, the integer LIF/Dense engine
(bit-exact with Lava 0.10.0's bit-accurate models), closed-loop scoring (a whole population at
once) and energy estimates. See docs/EMULATOR.md."""
from snnsweep.emulator.checkpoint import load_checkpoint
from snnsweep.emulator.convert import ChipNetwork, ConversionSettings, QuantisationReport, convert
from snnsweep.emulator.engine import ChipEngine, ChipLayer, ChipRecord
from snnsweep.emulator.score import ScoreConfig, score_checkpoint, score_members

__all__ = [
    "ChipEngine", "ChipLayer", "ChipNetwork", "ChipRecord", "ConversionSettings", "QuantisationReport",
    "ScoreConfig", "convert", "load_checkpoint", "score_checkpoint", "score_members",
]
