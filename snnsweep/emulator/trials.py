"""What the emulate commands do besides scoring: read `emulate-checkpoint --config` (`parse_config`),
score a stored trial on demand (`snnsweep emulate <trial-id>`: look up its checkpoint and parameters
in the results database, score it, optionally store the score in its table), and the rows both print.

This is the one place the emulator reads the results database; scoring itself
(`score_checkpoint`) only ever sees weights and a config dict.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session

from snnsweep.emulator.checkpoint import load_checkpoint
from snnsweep.emulator.score import ScoreConfig, score_checkpoint
from snnsweep.errors import UserError
from snnsweep.results import EmulatorScore, Trial, connect


def parse_config(text: str) -> dict[str, Any]:
    """A config given on the command line: JSON text, or the path of a JSON file."""
    source = text
    if not text.lstrip().startswith("{"):
        path = Path(text)
        if not path.is_file():
            raise UserError(f"--config is neither JSON nor a file: {text}")
        source = path.read_text()
    try:
        config = json.loads(source)
    except json.JSONDecodeError as exc:
        raise UserError(f"--config is not valid JSON: {exc}") from None
    if not isinstance(config, dict):
        raise UserError("--config must be a JSON object")
    return config


def trial_config(trial: Any) -> ScoreConfig:
    """The emulator's config of a stored trial (a `snnsweep.results.Trial`), from its row's columns."""
    return ScoreConfig.for_trial(trial.algorithm, trial.env_id, trial.sim_time, trial.timing, trial.encoding)


def score_trial(
    trial_id: int,
    episodes: int = 10,
    timing: str | None = None,
    db: str | None = None,
    save: bool = False,
    seed: int = 0,
    device: str | None = None,
) -> dict[str, Any]:
    """Score trial `trial_id`; with save=True its row in snn_emulator_scores is replaced by this score."""
    engine = connect(db, create=False, writes=save)  # --save on a ?mode=ro database: refused before scoring
    try:
        with Session(engine) as session:
            trial = session.get(Trial, trial_id)
            if trial is None:
                raise UserError(f"no trial {trial_id} in the results database")
            if trial.network != "snn":
                raise UserError(f"trial {trial_id} is an ANN ({trial.variant}); only spiking trials run on the emulator")
            if trial.status != "completed" or not trial.checkpoint_path:
                raise UserError(f"trial {trial_id} has no checkpoint (status {trial.status})")
            state = load_checkpoint(trial.checkpoint_path, trial.checkpoint_sha256)
            result = score_checkpoint(state, trial_config(trial), episodes=episodes, timing=timing, seed=seed,
                                      device=device)
            result["trial_id"] = trial_id
            if save:
                row = session.query(EmulatorScore).filter_by(trial_id=trial_id).one_or_none()
                if row is None:
                    row = EmulatorScore(trial_id=trial_id)
                    session.add(row)
                row.episodes, row.retention, row.error, row.scores = episodes, result["retention"], None, result
                session.commit()
    finally:
        engine.dispose()
    return result


SUMMARY_FIELDS = [  # (label, key, format) of the one-screen summary the CLI prints
    ("emulated return", "emulated_return_mean", "{:.2f}"),
    ("  std", "emulated_return_std", "{:.2f}"),
    ("float return (trained timing)", "float_return_mean", "{:.2f}"),
    ("float return (engine timing)", "float_same_timing_return_mean", "{:.2f}"),
    ("retention", "retention", "{:.3f}"),
    ("retention (same timing)", "retention_same_timing", "{:.3f}"),
    ("action agreement (DQN)", "action_agreement", "{:.3f}"),
    ("mean |action error| (TD3)", "action_error", "{:.4f}"),
    ("spikes / inference", "spikes_per_inference", "{:.1f}"),
    ("synaptic ops / inference", "synaptic_ops_per_inference", "{:.0f}"),
    ("neuron updates / inference", "neuron_updates_per_inference", "{:.0f}"),
    ("energy/inference, chip+host (nJ, estimate)", "energy_total_nj", "{:.2f}"),
    ("energy/inference, fp32 ANN (nJ, estimate)", "energy_ann_nj", "{:.2f}"),
]


def summary_rows(result: dict[str, Any]) -> list[tuple[str, str]]:
    rows = [("environment", result["env_id"]),
            ("timing: engine / trained", f"{result['timing']} / {result['trained_timing']}"),
            ("episodes (seeds)", f"{result['episodes']} ({result['seed']}..{result['seed'] + result['episodes'] - 1})")]
    for label, key, fmt in SUMMARY_FIELDS:
        value = result.get(key)
        if value is not None:
            rows.append((label, fmt.format(value)))
    rows.append(("firing rates per hidden layer", ", ".join(f"{r:.4f}" for r in result["firing_rates"])))
    return rows
