"""Driver-side writes: create a sweep with all its trials, claim it, record results, release it; for an
Optuna search also its trial budget, the rows of a trial as it starts, and the end of one that leaves
no result (pruned, failed by the search).

Only the driver writes. Each function is one transaction, so a driver killed at any point leaves
the database consistent: a trial is either pending/running (trained again on resume) or has its
full result. A checkpoint file is written (atomically) before the row that names it commits.

Fault injection (tests only, docs/RELIABILITY.md): with $SNNSWEEP_FAULT_PAUSE_IN_WRITE set to a file
path, `record_results` flushes its rows inside the open transaction, appends a line to that file and
sleeps $SNNSWEEP_FAULT_PAUSE_S (default 5) before committing, so a test can kill the driver in the
middle of a write, or read the database while the write lock is held.
"""
from __future__ import annotations

import datetime as dt
import hashlib
import json
import math
import os
import socket
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy import Engine, func, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from snnsweep import __version__
from snnsweep.errors import UserError, echo
from snnsweep.files import write_atomic
from snnsweep.results.engine import lock_for_writing
from snnsweep.results.schema import Artifact, EmulatorScore, Sweep, Trial, utcnow

STALE_HEARTBEAT_S = 120  # a driver on another host that has not written for this long is presumed dead
FAULT_PAUSE_ENV = "SNNSWEEP_FAULT_PAUSE_IN_WRITE"


@dataclass
class TrialRecord:
    """What the driver records for one finished member (built from a worker's MemberResult)."""

    trial_id: int
    status: str
    error: str | None
    host: str | None
    wall_time_s: float
    env_steps: int
    returns: list[float]
    metric: float | None
    solved: bool
    episodes_to_solve: int | None
    firing_rates: list[float]
    extra: dict[str, Any]
    checkpoint: bytes | None = None
    artifacts: dict[str, bytes] | None = None
    emulator: dict[str, Any] | None = None
    emulator_episodes: int | None = None


def _plain(value: Any) -> Any:
    """JSON-able copy of an agent's extras (numpy scalars and arrays become numbers and lists)."""

    def default(o: Any) -> Any:
        if hasattr(o, "tolist"):
            return o.tolist()
        return str(o)

    return json.loads(json.dumps(value, default=default))


def _finite(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def _emulator_score(trial_id: int, episodes: int | None, scores: dict[str, Any]) -> EmulatorScore:
    """A trial's emulator row from its scores dict: the error and a finite retention in their own columns."""
    retention = scores.get("retention")
    return EmulatorScore(trial_id=trial_id, episodes=episodes, error=scores.get("error"),
                         retention=_finite(retention) if isinstance(retention, (int, float)) else None, scores=scores)


def create_or_verify_sweep(
    engine: Engine, *, name: str, kind: str, algorithm: str, preset: str, spec_path: str, spec_toml: str,
    spec_json: dict[str, Any], spec_hash: str, trials: Sequence[dict[str, Any]],
) -> int:
    """The sweep's id; creates the sweep and all its trial rows (pending) in one transaction if new."""
    args = (engine, name, kind, algorithm, preset, spec_path, spec_toml, spec_json, spec_hash, trials)
    try:
        return _create_or_verify(*args)
    except IntegrityError:  # another driver created it between our check and our insert: verify theirs
        return _create_or_verify(*args)


def _create_or_verify(
    engine: Engine, name: str, kind: str, algorithm: str, preset: str, spec_path: str, spec_toml: str,
    spec_json: dict[str, Any], spec_hash: str, trials: Sequence[dict[str, Any]],
) -> int:
    # an existing sweep is only read (its spec hash never changes): no write lock, which a running
    # driver may be holding while it writes results
    with Session(engine) as s:
        existing = s.scalars(select(Sweep).where(Sweep.name == name)).one_or_none()
        if existing is not None:
            return _verified(existing, name, spec_hash)
    with Session(engine) as s, s.begin():
        lock_for_writing(s.connection())
        existing = s.scalars(select(Sweep).where(Sweep.name == name)).one_or_none()
        if existing is not None:  # created since the read above
            return _verified(existing, name, spec_hash)
        sweep = Sweep(
            name=name, kind=kind, algorithm=algorithm, preset=preset, spec_path=spec_path, spec_toml=spec_toml,
            spec_json=spec_json, spec_hash=spec_hash, status="pending", n_trials=len(trials), version=__version__,
        )
        s.add(sweep)
        s.flush()
        s.add_all(Trial(sweep_id=sweep.id, status="pending", **t) for t in trials)
        return sweep.id


def restore_sweep(engine: Engine, sweep: dict[str, Any], trials: Sequence[dict[str, Any]],
                  scores: Mapping[int, dict[str, Any]], artifacts: Mapping[int, dict[str, bytes]] | None = None,
                  checkpoint_dir: Path | None = None) -> int:
    """A sweep rebuilt from its export in one transaction: its record, every trial row (`scores`: the emulator
    score of the trial at that position of `trials`; `artifacts`: its files by name, written into
    `checkpoint_dir` as the driver writes them). Refused if the name is taken; its id. A failed
    transaction removes the files it wrote."""
    written: list[Path] = []
    try:
        with Session(engine) as s, s.begin():
            lock_for_writing(s.connection())
            if s.scalars(select(Sweep.id).where(Sweep.name == sweep["name"])).one_or_none() is not None:
                raise UserError(f"the database already has a sweep named {echo(sweep['name'])}; import into another --db")
            row = Sweep(**sweep, n_trials=len(trials))
            s.add(row)
            s.flush()
            objs = [Trial(sweep_id=row.id, **t) for t in trials]
            s.add_all(objs)
            s.flush()
            for i, score in scores.items():
                s.add(_emulator_score(objs[i].id, score.get("episodes"), score))
            for i, files in (artifacts or {}).items():
                for name, data in files.items():
                    path = _artifact_path(checkpoint_dir, objs[i].id, name)
                    sha = _write_atomic(path, data)
                    written.append(path)
                    s.add(Artifact(trial_id=objs[i].id, name=name, path=str(path), sha256=sha))
            return row.id
    except BaseException:
        for path in written:
            path.unlink(missing_ok=True)
        raise


def _artifact_path(checkpoint_dir: Path | None, trial_id: int, name: str) -> Path:
    """Where a trial's artifact lives: beside its checkpoint, <dir>/<id>.<name> (the name made file-safe)."""
    if checkpoint_dir is None:
        raise ValueError("artifacts need a checkpoint folder")
    safe = "".join(c if c.isalnum() or c in "._-" else "_" for c in name)
    return checkpoint_dir / f"{trial_id}.{safe}"


def _verified(existing: Sweep, name: str, spec_hash: str) -> int:
    if existing.spec_hash != spec_hash:
        raise UserError(
            f"a sweep named {echo(name)} already exists with a different spec (hash {existing.spec_hash[:12]} vs "
            f"{spec_hash[:12]}); choose a new --name, or `snnsweep resume {name}` to finish the old one"
        )
    return existing.id


def _alive(host: str | None, pid: int | None, heartbeat) -> bool:  # noqa: ANN001
    if host is None or pid is None:
        return False
    if host == socket.gethostname():
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return True
    return heartbeat is not None and (utcnow() - heartbeat).total_seconds() < STALE_HEARTBEAT_S


CLAIM_TRIES = 5  # compare-and-swap rounds before giving up (each lost round means another driver moved the claim)


def claim_sweep(engine: Engine, sweep_id: int) -> None:
    """Make this process the sweep's driver; refuse if another live driver holds it.

    The claim is one compare-and-swap: read who holds it, then one conditional UPDATE that takes it only
    if the holder is still the one read, checked by its rowcount. Of drivers that race for a free (or a
    dead driver's) claim, exactly one UPDATE matches; the others re-read, find a live driver, and are
    refused. SQLite serialises the UPDATEs; PostgreSQL re-checks the WHERE on the row a concurrent
    UPDATE committed. Trials a dead driver left `running` go back to `pending` (their work was lost).
    """
    me = (socket.gethostname(), os.getpid())
    for _ in range(CLAIM_TRIES):
        with Session(engine) as s:
            sweep = s.get_one(Sweep, sweep_id)
            name, holder, beat = sweep.name, (sweep.driver_host, sweep.driver_pid), sweep.heartbeat_at
        if holder != me and _alive(holder[0], holder[1], beat):
            raise UserError(
                f"sweep {echo(name)} is already being run by process {holder[1]} on {holder[0]}; "
                "wait for it to finish (or stop it) before starting another driver"
            )
        with Session(engine) as s, s.begin():
            taken = s.execute(
                update(Sweep)
                .where(Sweep.id == sweep_id, Sweep.driver_host.is_not_distinct_from(holder[0]),
                       Sweep.driver_pid.is_not_distinct_from(holder[1]))
                .values(driver_host=me[0], driver_pid=me[1], heartbeat_at=utcnow(), status="running",
                        started_at=func.coalesce(Sweep.started_at, utcnow()), finished_at=None)
                .execution_options(synchronize_session=False)
            ).rowcount
            if taken == 1:
                s.execute(update(Trial).where(Trial.sweep_id == sweep_id, Trial.status == "running")
                          .values(status="pending", host=None))
                return
    raise UserError(f"sweep {echo(name)}: could not take the driver claim ({CLAIM_TRIES} drivers raced for it); "
                    "try again")


def heartbeat(engine: Engine, sweep_id: int) -> None:
    with Session(engine) as s, s.begin():
        s.execute(update(Sweep).where(Sweep.id == sweep_id).values(heartbeat_at=utcnow()))


def release_sweep(engine: Engine, sweep_id: int, status: str) -> None:
    """Hand the sweep back: running trials become pending again, the driver claim is cleared.

    Only the claim's holder releases it: a driver whose claim another one took over (its heartbeat went
    stale) leaves the new driver's sweep and running trials alone.
    """
    host, pid = socket.gethostname(), os.getpid()
    with Session(engine) as s, s.begin():
        finished = utcnow() if status in ("completed", "failed") else None
        held = s.execute(
            update(Sweep).where(Sweep.id == sweep_id, Sweep.driver_host == host, Sweep.driver_pid == pid)
            .values(status=status, driver_host=None, driver_pid=None, heartbeat_at=utcnow(),
                    finished_at=func.coalesce(finished, Sweep.finished_at))
            .execution_options(synchronize_session=False)
        ).rowcount
        if held:
            s.execute(update(Trial).where(Trial.sweep_id == sweep_id, Trial.status == "running").values(status="pending"))


def todo_trials(engine: Engine, sweep_id: int, retry_failed: bool = False) -> dict[str, int]:
    """key -> trial id of every trial still to train."""
    statuses = ["pending", "running"] + (["failed"] if retry_failed else [])
    with Session(engine) as s:
        rows = s.execute(
            select(Trial.key, Trial.id).where(Trial.sweep_id == sweep_id, Trial.status.in_(statuses)).order_by(Trial.index)
        )
        return {k: i for k, i in rows}


def mark_running(engine: Engine, sweep_id: int, trial_ids: Iterable[int]) -> None:
    ids = list(trial_ids)
    with Session(engine) as s, s.begin():
        s.execute(
            update(Trial).where(Trial.id.in_(ids), Trial.status != "completed")
            .values(status="running", started_at=utcnow(), attempts=Trial.attempts + 1, error=None)
        )
        s.execute(update(Sweep).where(Sweep.id == sweep_id).values(heartbeat_at=utcnow()))


def _write_atomic(path: Path, data: bytes) -> str:
    """Write `data` whole or not at all; its sha256."""
    write_atomic(path, data)
    return hashlib.sha256(data).hexdigest()


def record_results(engine: Engine, sweep_id: int, records: Sequence[TrialRecord], checkpoint_dir: Path) -> None:
    """Write checkpoint files, then every record of a population in one transaction."""
    files: dict[int, tuple[str, str]] = {}
    artifacts: dict[int, list[tuple[str, str, str]]] = {}
    for rec in records:
        if rec.checkpoint is not None:
            path = checkpoint_dir / f"{rec.trial_id}.pt"
            files[rec.trial_id] = (str(path), _write_atomic(path, rec.checkpoint))
        for aname, data in (rec.artifacts or {}).items():
            path = _artifact_path(checkpoint_dir, rec.trial_id, aname)
            artifacts.setdefault(rec.trial_id, []).append((aname, str(path), _write_atomic(path, data)))
    with Session(engine) as s, s.begin():
        for rec in records:
            trial = s.get_one(Trial, rec.trial_id)
            if trial.status == "completed":
                continue  # recorded already (a retried population finishing twice): keep the first
            rates = list(rec.firing_rates or [])
            trial.status, trial.error, trial.host = rec.status, rec.error, rec.host
            trial.finished_at, trial.wall_time_s, trial.env_steps = utcnow(), rec.wall_time_s, rec.env_steps
            trial.returns = [float(r) for r in rec.returns]
            trial.metric, trial.solved, trial.episodes_to_solve = _finite(rec.metric), rec.solved, rec.episodes_to_solve
            trial.firing_rates = rates
            trial.firing_rate_l1 = _finite(rates[0]) if len(rates) > 0 else None
            trial.firing_rate_l2 = _finite(rates[1]) if len(rates) > 1 else None
            trial.extra = _plain(rec.extra or {})
            trial.checkpoint_path, trial.checkpoint_sha256 = files.get(rec.trial_id, (None, None))
            for aname, path, sha in artifacts.get(rec.trial_id, []):
                s.add(Artifact(trial_id=rec.trial_id, name=aname, path=path, sha256=sha))
            if rec.emulator is not None:
                s.execute(EmulatorScore.__table__.delete().where(EmulatorScore.trial_id == rec.trial_id))
                s.add(_emulator_score(rec.trial_id, rec.emulator_episodes, _plain(rec.emulator)))
        _fault_pause(s)
        s.execute(update(Sweep).where(Sweep.id == sweep_id).values(heartbeat_at=utcnow()))


def _fault_pause(s: Session) -> None:
    """The test-only injection point inside the results transaction (see the module docstring)."""
    marker = os.environ.get(FAULT_PAUSE_ENV)
    if marker:
        s.flush()  # the rows are sent to SQLite, the transaction holds the write lock, nothing is committed
        with open(marker, "a") as f:
            f.write(f"{os.getpid()}\n")
        time.sleep(float(os.environ.get("SNNSWEEP_FAULT_PAUSE_S", "5")))


def set_trial_budget(engine: Engine, sweep_id: int, n_trials: int) -> None:
    """n_trials of an Optuna search: its trial budget, as last asked for (its rows are added as trials start)."""
    with Session(engine) as s, s.begin():
        s.execute(update(Sweep).where(Sweep.id == sweep_id).values(n_trials=n_trials))


def start_trials(engine: Engine, sweep_id: int, rows: Sequence[dict[str, Any]]) -> list[int]:
    """Add the rows of trials that start training now (an Optuna trial's seeds: running, first attempt); their ids."""
    with Session(engine) as s, s.begin():
        objs = [Trial(sweep_id=sweep_id, **r, status="running", attempts=1, started_at=utcnow()) for r in rows]
        s.add_all(objs)
        s.flush()
        return [o.id for o in objs]


@dataclass
class TrialEnd:
    """How the rows of a trial end without a result of their own: pruned, or failed by the search."""

    status: str  # pruned | failed
    error: str | None
    env_steps: int
    extra: dict[str, Any]
    finished_at: dt.datetime | None = None  # None: now


def _end_values(end: TrialEnd) -> dict[str, Any]:
    return dict(status=end.status, error=end.error, finished_at=end.finished_at or utcnow(), env_steps=end.env_steps,
                extra=end.extra)


def end_trials(engine: Engine, trial_ids: Sequence[int], end: TrialEnd) -> None:
    with Session(engine) as s, s.begin():
        s.execute(update(Trial).where(Trial.id.in_(list(trial_ids))).values(**_end_values(end)))


OPEN_STATUSES = ("pending", "running")


def settle_open_trials(engine: Engine, sweep_id: int, *, failed: Sequence[int], error: str,
                       ends: Mapping[int, TrialEnd]) -> None:
    """In one transaction, the rows still pending or running of a search's trials (by `index`, the trial's
    number): those of `failed` fail with `error`, those of a trial in `ends` take that end."""
    with Session(engine) as s, s.begin():
        if failed:
            s.execute(update(Trial).where(
                Trial.sweep_id == sweep_id, Trial.index.in_(list(failed)), Trial.status.in_(OPEN_STATUSES)
            ).values(status="failed", error=error, finished_at=utcnow()))
        stale = set(s.scalars(select(Trial.index).where(
            Trial.sweep_id == sweep_id, Trial.index.in_(list(ends)), Trial.status.in_(OPEN_STATUSES))).all())
        for number in sorted(stale):
            s.execute(update(Trial).where(
                Trial.sweep_id == sweep_id, Trial.index == number, Trial.status.in_(OPEN_STATUSES)
            ).values(**_end_values(ends[number])))


def sweep_by_name(engine: Engine, name: str) -> Sweep:
    with Session(engine, expire_on_commit=False) as s:
        sweep = s.scalars(select(Sweep).where(Sweep.name == name)).one_or_none()
        if sweep is None:
            known = s.scalars(select(Sweep.name).order_by(Sweep.created_at)).all()
            hint = f"; known sweeps: {', '.join(known[-10:])}" if known else "; the database has no sweeps yet"
            raise UserError(f"no sweep named {echo(name)}{hint}")
        s.expunge(sweep)
        return sweep
