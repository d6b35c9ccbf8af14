"""A sweep's results as one compact file (no checkpoints) that snnsweep reads back like the database.

`export_sweep` writes `<name>.csv.gz`: one row per trial with every parameter and outcome of
`load_trials` (learning curve, firing rates, emulator score as JSON text), plus a header line
holding the sweep's own record (spec, preset, times) as JSON. `load_export` returns the same frame
`load_trials` does (same columns, same types), so tables, figures and the dashboards' builders
work on an export exactly as on a live database: results that outlive the machine they ran on.

The files a trial produced besides its checkpoint (a TD3 actor's spike raster, which Fig. 6 draws)
travel in one more column, `artifacts` (JSON: name -> base64 of the file, checked against the sha256
recorded with it); `export_artifacts` reads them back by trial key. Checkpoints stay out, and so do the
artifacts named in `leave_out` (a grid point's best-window weights, `best.pt`, are about 23 KB each: a
repository keeps the results of a 5,000-point plane without its models).
"""
from __future__ import annotations

import base64
import datetime as dt
import gzip
import io
import json
import math
import sys
from collections.abc import Collection
from pathlib import Path
from typing import Any

import pandas as pd
from sqlalchemy import Engine

from snnsweep.errors import UserError
from snnsweep.files import write_atomic
from snnsweep.results.artifacts import trial_artifacts
from snnsweep.results.engine import connect
from snnsweep.results.queries import TRIAL_COLUMNS, load_trials, trials_frame
from snnsweep.results.store import sweep_by_name

HEADER = "# snnsweep export "
JSON_COLUMNS = ("returns", "firing_rates", "extra", "emulator")
ARTIFACTS_COLUMN = "artifacts"
# where a trial ran and its checkpoint file mean nothing away from that machine
DROPPED = ("host", "checkpoint_path")
EXPORT_COLUMNS = [c for c in TRIAL_COLUMNS if c not in DROPPED]
INTEGER_COLUMNS = ("trial_id", "index", "sim_time", "seed", "budget", "episodes_to_solve", "env_steps", "attempts")
FLOAT_COLUMNS = ("alpha", "beta", "threshold", "sigma", "metric", "firing_rate_l1", "firing_rate_l2", "wall_time_s",
                 "emulator_retention")


def _plain(value: Any) -> Any:
    """JSON-safe: NaN/inf become null, numpy scalars plain numbers."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if hasattr(value, "item") and not isinstance(value, (str, bytes)):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def export_sweep(db: Any, sweep: str, path: str | Path, leave_out: Collection[str] = ()) -> Path:
    """Write sweep `sweep` of database `db` to `path` (.csv.gz), without the artifacts named in `leave_out`;
    returns the path written."""
    path = Path(path)
    if not path.name.endswith(".csv.gz"):
        raise UserError(f"export file must end in .csv.gz, got {path.name!r}")
    trials = load_trials(db, sweep)
    engine = db if isinstance(db, Engine) else connect(db, create=False)
    try:
        sw = sweep_by_name(engine, sweep)
        record = {"name": sw.name, "kind": sw.kind, "algorithm": sw.algorithm, "preset": sw.preset,
                  "status": sw.status, "n_trials": sw.n_trials, "version": sw.version, "spec_hash": sw.spec_hash,
                  "spec_toml": sw.spec_toml, "spec_json": sw.spec_json, "created_at": sw.created_at,
                  "started_at": sw.started_at, "finished_at": sw.finished_at}
        files, missing = trial_artifacts(engine, sweep, skip=set(leave_out))
    finally:
        if engine is not db:
            engine.dispose()
    for line in missing:  # the rest of the export is whole: a raster's loss must not cost the results
        print(f"notice: {line}; exported without it", file=sys.stderr)
    frame = trials[EXPORT_COLUMNS].copy()
    for col in JSON_COLUMNS:
        frame[col] = [json.dumps(_plain(v), separators=(",", ":")) if v is not None else "" for v in frame[col]]
    frame[ARTIFACTS_COLUMN] = [
        json.dumps({n: base64.b64encode(b).decode("ascii") for n, b in files[int(t)].items()}) if int(t) in files else ""
        for t in frame["trial_id"]]
    text = io.StringIO()
    text.write(HEADER + json.dumps(_plain(record), separators=(",", ":"), default=str) + "\n")
    frame.to_csv(text, index=False)
    write_atomic(path, gzip.compress(text.getvalue().encode(), mtime=0))
    return path


def _read(path: str | Path) -> tuple[dict[str, Any], pd.DataFrame]:
    """(the header's record, the rows as text cells) of an export file."""
    path = Path(path)
    try:
        raw = gzip.decompress(path.read_bytes()).decode()
    except FileNotFoundError:
        raise UserError(f"no export file {path}") from None
    except (OSError, EOFError, UnicodeDecodeError) as exc:
        raise UserError(f"{path} is not a snnsweep export ({exc})") from None
    first, _, body = raw.partition("\n")
    if not first.startswith(HEADER):
        raise UserError(f"{path} is not a snnsweep export (no header line)")
    return json.loads(first[len(HEADER):]), pd.read_csv(io.StringIO(body), dtype=object, keep_default_na=False)


def read_export(path: str | Path) -> tuple[dict[str, Any], pd.DataFrame]:
    """(the sweep's record, its trials as load_trials returns them) from an export file."""
    record, frame = _read(path)
    missing = [c for c in EXPORT_COLUMNS if c not in frame.columns]
    if missing:
        raise UserError(f"{path} lacks the columns {', '.join(missing)}")
    records = []
    for row in frame.to_dict(orient="records"):
        rec = {c: _cell(c, row[c]) for c in EXPORT_COLUMNS}
        rec.update({c: None for c in DROPPED})
        rec["returns"], rec["firing_rates"], rec["extra"] = rec["returns"] or [], rec["firing_rates"] or [], rec["extra"] or {}
        records.append(rec)
    return record, trials_frame(records)


def _cell(column: str, text: str) -> Any:
    """One CSV cell back to the Python value the database gives (None for an empty cell)."""
    if text == "":
        return None
    if column in JSON_COLUMNS:
        return json.loads(text)
    if column in INTEGER_COLUMNS:
        return int(float(text))
    if column in FLOAT_COLUMNS:
        return float(text)
    if column == "solved":
        return text == "True"
    if column in ("started_at", "finished_at"):
        return dt.datetime.fromisoformat(text)
    return text


def load_export(path: str | Path) -> pd.DataFrame:
    """The trials of an export, as `load_trials` returns them from a database."""
    return read_export(path)[1]


def export_artifacts(path: str | Path) -> dict[str, dict[str, bytes]]:
    """Per trial key, the files an export carries by name (an export written before they travelled: none)."""
    frame = _read(path)[1]
    if ARTIFACTS_COLUMN not in frame.columns:
        return {}
    return {key: {n: base64.b64decode(b) for n, b in json.loads(cell).items()}
            for key, cell in zip(frame["key"], frame[ARTIFACTS_COLUMN]) if cell}
