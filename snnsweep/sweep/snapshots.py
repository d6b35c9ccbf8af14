"""A sweep's snapshot folder (storage/snapshots/<sweep>/): which population continues from which file.

Training a resumable algorithm (TD3) writes one snapshot file per population, replaced as it goes
(snnsweep.agents.td3.snapshot). The file is named after the population's trials, and
`populations.json` maps each name to its trial ids, so that a resume trains those trials as the
same population again (`continuable`, then split_populations(keep=...)) and picks the file up
instead of starting from zero. The driver removes a snapshot once its population's results are
recorded, and at every start all snapshots no population of that run continues from: the folder
never holds more than one snapshot per population in flight or still to run.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
from collections.abc import Sequence
from pathlib import Path

from snnsweep.files import write_atomic
from snnsweep.sweep.populations import Population

MANIFEST = "populations.json"


def snapshot_name(trial_ids: Sequence[int]) -> str:
    """The snapshot file of the population of these trials (the same name for the same trials, in any order)."""
    key = ",".join(str(t) for t in sorted(trial_ids))
    return f"trials-{min(trial_ids)}-{hashlib.sha256(key.encode()).hexdigest()[:16]}.snapshot"


def _manifest(folder: Path) -> dict[str, list[int]]:
    try:
        data = json.loads((folder / MANIFEST).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    if not isinstance(data, dict):
        return {}
    return {k: v for k, v in data.items() if isinstance(v, list) and all(isinstance(t, int) for t in v)}


def continuable(folder: Path, todo: set[int]) -> list[list[int]]:
    """The trial ids of every population that left a snapshot in `folder` and whose trials all still wait."""
    return [ids for name, ids in _manifest(folder).items()
            if ids and set(ids) <= todo and snapshot_name(ids) == name and (folder / name).is_file()]


def assign(folder: Path, pops: Sequence[Population]) -> None:
    """Give each population its snapshot path in `folder`, record them in the manifest, and remove every
    other snapshot there and what a killed writer left half-written (nothing writes yet: the sweep's claim
    is ours and no work is out). A folder that cannot be written costs the snapshots, never the sweep."""
    names = {}
    for pop in pops:
        name = snapshot_name(pop.trial_ids)
        pop.snapshot = str(folder / name)
        names[name] = sorted(pop.trial_ids)
    with contextlib.suppress(OSError):
        if names:
            write_atomic(folder / MANIFEST, json.dumps(names, indent=1))
        if folder.is_dir():
            for path in [*folder.glob("*.snapshot"), *folder.glob(".*.tmp")]:
                if path.name not in names:
                    path.unlink(missing_ok=True)
            if not names:
                (folder / MANIFEST).unlink(missing_ok=True)
                folder.rmdir()  # only if empty
