"""The files a trial produced besides its checkpoint (a TD3 actor's spike raster, `raster.npz`), read back
from where the driver wrote them: the paths the database records, checked against their recorded sha256.

A stored path is relative to the folder the sweep ran from (the driver's `--storage`, usually relative)
or absolute; a relative one is looked up from the working folder, then beside the database and one
folder up (the usual `storage/` beside `results.db`), so that a database opened from elsewhere still
finds its files.
"""
from __future__ import annotations

import hashlib
from collections.abc import Collection
from pathlib import Path

from sqlalchemy import Engine, select
from sqlalchemy.orm import Session

from snnsweep.errors import UserError
from snnsweep.results.engine import sqlite_path
from snnsweep.results.schema import Artifact, Sweep, Trial


def stored_file(path: str | Path, db_url: str | None) -> Path | None:
    """The existing file a path recorded in the database `db_url` names (None: none found)."""
    p = Path(path)
    if p.is_absolute():
        return p if p.exists() else None
    db_file = sqlite_path(db_url) if db_url else None
    bases = [Path.cwd()] + ([db_file.parent, db_file.parent.parent] if db_file is not None else [])
    return next((b / p for b in bases if (b / p).exists()), None)


def recorded(engine: Engine, sweep: str, name: str | None = None) -> list[tuple[int, str, str, str]]:
    """(trial id, name, path, sha256) of every artifact recorded for `sweep`'s trials (only `name`'s if given)."""
    query = (select(Artifact.trial_id, Artifact.name, Artifact.path, Artifact.sha256)
             .join(Trial, Trial.id == Artifact.trial_id).join(Sweep, Sweep.id == Trial.sweep_id)
             .where(Sweep.name == sweep).order_by(Artifact.trial_id, Artifact.name))
    with Session(engine) as s:
        return [tuple(r) for r in s.execute(query if name is None else query.where(Artifact.name == name)).all()]


def trial_artifacts(engine: Engine, sweep: str, skip: Collection[str] = ()) -> tuple[dict[int, dict[str, bytes]], list[str]]:
    """Per trial id of `sweep`, its artifacts' bytes by name (those named in `skip` not read), each matching
    its recorded sha256; and one line per artifact left out (its file missing or changed since it was recorded).
    A name in `skip` that no trial recorded is a UserError: a misspelt one would read every file meant to stay out."""
    rows = recorded(engine, sweep)
    names = {name for _, name, _, _ in rows}
    unknown = sorted(set(skip) - names)
    if unknown:
        raise UserError(f"sweep {sweep!r} has no artifact named {', '.join(map(repr, unknown))} "
                        f"(it has: {', '.join(sorted(names)) or 'none'})")
    found: dict[int, dict[str, bytes]] = {}
    left_out = []
    for trial_id, name, path, sha in rows:
        if name in skip:
            continue
        file = stored_file(path, engine.url.render_as_string(hide_password=False))
        data = file.read_bytes() if file is not None else None
        if data is None:
            left_out.append(f"trial {trial_id}'s {name} ({path}) is missing")
        elif hashlib.sha256(data).hexdigest() != sha:
            left_out.append(f"trial {trial_id}'s {name} ({file}) does not match its recorded sha256")
        else:
            found.setdefault(int(trial_id), {})[name] = data
    return found, left_out
