"""The results database: schema (tables prefixed `snn_`), engine setup, driver writes, pandas queries."""
from snnsweep.results.engine import DEFAULT_DB, connect, connect_readonly, resolve_url
from snnsweep.results.export import export_sweep, load_export
from snnsweep.results.queries import (
    TRIAL_COLUMNS,
    best_configurations,
    crossing_counts,
    emulator_summary,
    load_sweeps,
    load_trials,
    run_query,
    variant_summary,
)
from snnsweep.results.schema import SCHEMA_VERSION, Artifact, EmulatorScore, Meta, Sweep, Trial

__all__ = [
    "DEFAULT_DB", "SCHEMA_VERSION", "TRIAL_COLUMNS", "Artifact", "EmulatorScore", "Meta", "Sweep", "Trial",
    "best_configurations", "connect", "connect_readonly", "crossing_counts", "emulator_summary", "export_sweep",
    "load_export", "load_sweeps", "load_trials",
    "resolve_url", "run_query", "variant_summary",
]
