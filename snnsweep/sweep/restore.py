"""A grid or TD3 sweep rebuilt from its export (`snnsweep import`), so `snnsweep resume` trains what it lacks.

An export keeps every trial's parameters and outcome but not the machine it ran on: the database and
the checkpoints may be gone while the export, kept in a repository, remains. Importing recreates the
sweep's record from the export's header (its TOML, preset and hash, checked to validate to the same
hash on this version), and its trial rows from the spec's own expansion (the settings a trial trains
with are not exported), each carrying the exported outcome of the trial with the same key. Trials
without a result (pending, or running when the export was taken) stay pending. Checkpoints are not
in an export: imported results have none (the emulator scores are kept, and the files an export
carries, the TD3 spike rasters, are written into the storage folder as the driver writes them).

An Optuna search is refused: its sampler's history lives in Optuna's tables, which an export does not hold.
"""
from __future__ import annotations

import datetime as dt
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd
from sqlalchemy.exc import DBAPIError

from snnsweep.errors import UserError, echo, error_reason
from snnsweep.results import connect, store
from snnsweep.results.export import export_artifacts, read_export
from snnsweep.spec import check_sweep_name, parse_spec
from snnsweep.sweep.driver import trial_rows
from snnsweep.sweep.grid import expand

RESULT_STATUSES = ("completed", "failed")
# the columns of a trial's row that its export gives back (the rest come from the spec's expansion)
OUTCOME_COLUMNS = ("status", "error", "attempts", "started_at", "finished_at", "wall_time_s", "env_steps", "returns",
                   "metric", "solved", "episodes_to_solve", "firing_rates", "firing_rate_l1", "firing_rate_l2", "extra")


@dataclass
class Imported:
    sweep: str
    total: int
    statuses: Counter


def _value(v: Any) -> Any:
    """A frame cell as the database column takes it (pandas' missing values become None)."""
    if isinstance(v, (list, dict)):
        return v
    if v is None or v is pd.NA or v is pd.NaT or (isinstance(v, float) and v != v):
        return None
    if isinstance(v, pd.Timestamp):
        return v.to_pydatetime()
    return v.item() if hasattr(v, "item") else v


def _time(text: Any) -> dt.datetime | None:
    return dt.datetime.fromisoformat(text) if isinstance(text, str) and text else None


def import_sweep(path: str | Path, db: str | None, storage: str | Path = "storage") -> Imported:
    """Recreate the sweep of export `path` in database `db` (created if missing), its artifacts under
    `storage`'s checkpoints/<sweep>/; nothing is written on error."""
    record, frame = read_export(path)
    name = check_sweep_name(str(record.get("name") or ""))
    if record.get("kind") not in ("grid", "td3"):
        raise UserError(f"{path}: sweep {echo(name)} is an Optuna search ({record.get('kind')}); only grid and td3 "
                        "sweeps can be imported (a search's sampler history is not in an export)")
    spec = parse_spec(record["spec_toml"], f"{name}.toml", record.get("preset") or None)
    if spec.spec_hash != record.get("spec_hash"):
        raise UserError(f"{path}: its spec no longer validates to the hash it was exported with (exported by "
                        f"snnsweep {record.get('version')}?); it cannot be resumed on this version")
    rows = trial_rows(spec, expand(spec))
    exported = {k: r for k, r in zip(frame["key"], frame.to_dict(orient="records"))}
    unknown = sorted(set(exported) - {r["key"] for r in rows})
    if unknown:
        raise UserError(f"{path}: {len(unknown)} exported trials are not in the sweep's spec (first: {unknown[0]})")
    files = export_artifacts(path)
    trials, scores, artifacts = [], {}, {}
    for row in rows:
        ex = exported.get(row["key"])
        if ex is not None and ex["status"] in RESULT_STATUSES:
            row = {**row, **{c: _value(ex[c]) for c in OUTCOME_COLUMNS}}
            if isinstance(ex["emulator"], dict):
                scores[len(trials)] = ex["emulator"]
            if row["key"] in files:
                artifacts[len(trials)] = files[row["key"]]
        else:
            row = {**row, "status": "pending"}
        trials.append(row)
    statuses = Counter(t["status"] for t in trials)
    done = statuses["completed"] + statuses["failed"] == len(trials)
    sweep = dict(name=name, kind=spec.kind, algorithm=spec.algorithm, preset=spec.preset, spec_path=spec.path,
                 spec_toml=spec.source, spec_json=spec.resolved, spec_hash=spec.spec_hash,
                 status="completed" if done else "interrupted", version=str(record.get("version") or ""),
                 created_at=_time(record.get("created_at")), started_at=_time(record.get("started_at")),
                 finished_at=_time(record.get("finished_at")))
    sweep = {k: v for k, v in sweep.items() if v is not None}  # an unknown time takes the column's default
    folder = Path(storage).resolve() / "checkpoints" / name
    engine = connect(db)
    try:
        store.restore_sweep(engine, sweep, trials, scores, artifacts, folder)
    except DBAPIError as exc:  # the transaction rolled back and restore_sweep removed the files it wrote
        raise UserError(f"{path}: importing {echo(name)} failed in the database ({error_reason(exc)}); "
                        "nothing was imported") from None
    except OSError as exc:
        raise UserError(f"{path}: cannot write its spike rasters under {echo(str(folder))} "
                        f"({error_reason(exc)}); nothing was imported") from None
    finally:
        engine.dispose()
    return Imported(name, len(trials), statuses)
