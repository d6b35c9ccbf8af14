"""The few reads the dashboards need beyond snnsweep.results' frames (read-only, on an engine they are given)."""
from __future__ import annotations

from typing import Any

from sqlalchemy import Engine, func, select
from sqlalchemy.orm import Session

from snnsweep.results.schema import Sweep, Trial

STATUSES = ("completed", "pruned", "failed", "running", "pending")


def status_counts(engine: Engine) -> dict[str, dict[str, int]]:
    """sweep name -> trials per status, every status of the schema (load_sweeps leaves out 'pruned')."""
    out: dict[str, dict[str, int]] = {}
    with Session(engine) as s:
        for name in s.scalars(select(Sweep.name)):
            out[name] = dict.fromkeys(STATUSES, 0)
        rows = s.execute(select(Sweep.name, Trial.status, func.count()).join(Trial, Trial.sweep_id == Sweep.id)
                         .group_by(Sweep.name, Trial.status))
        for name, status, n in rows:
            out.setdefault(name, dict.fromkeys(STATUSES, 0))[status] = int(n)
    return out


def trial_settings(engine: Engine, sweep: str, keys: tuple[str, ...]) -> dict[int, dict[str, Any]]:
    """trial id -> the named agent settings the trial trained with (e.g. eval_every), for the page's notes."""
    with Session(engine) as s:
        rows = s.execute(select(Trial.id, Trial.settings).join(Sweep, Sweep.id == Trial.sweep_id)
                         .where(Sweep.name == sweep))
        return {int(tid): {k: (settings or {}).get(k) for k in keys} for tid, settings in rows}
