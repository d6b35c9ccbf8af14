"""The driver loop: expand a spec, record the sweep, run what has no result, record results as they come.

The driver is the only writer of the database. It keeps at most `executor.slots` populations in
flight (so "running" in the database means running; on a cluster the limit grows as nodes join),
records each finished population in one transaction, and on Ctrl-C stops the work in flight,
returns its trials to pending and raises SweepInterrupted (the CLI prints the resume command and
exits 130). A sweep is its name plus the hash of its resolved spec: running it again, or `resume`,
trains only the trials without a result.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from sqlalchemy import Engine, func, select
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session

from snnsweep.agents.compiling import show_notice
from snnsweep.errors import UserError, error_reason
from snnsweep.files import remove_snapshot
from snnsweep.results import store
from snnsweep.results.schema import Trial
from snnsweep.spec import SweepSpec, check_sweep_name, parse_spec
from snnsweep.sweep import snapshots
from snnsweep.sweep.algorithms import get_algorithm
from snnsweep.sweep.core import claimed, default_sweep_name, trial_records, trial_row
from snnsweep.sweep.executors import Executor, InlineExecutor, make_executor
from snnsweep.sweep.grid import TrialPlan, expand
from snnsweep.sweep.interrupts import Interrupted
from snnsweep.sweep.populations import Population, settings_for, split_populations

WAIT_S = 1.0


class Reporter(Protocol):
    """Live progress; the CLI's is a rich progress bar, tests pass None."""

    def start(self, sweep: str, total: int, done: int, failed: int) -> None: ...
    def update(self, done: int, failed: int, running: int, partial: float) -> None: ...
    def stop(self) -> None: ...


class StorageError(UserError):
    """The database or the checkpoint folder cannot be written (disk full, read-only): resumable.

    The driver knows the sweep's name; the command that ran it knows its options, and names the whole
    resume command (`resumed_with`)."""

    def __init__(self, name: str, where: str, reason: str, resume: str | None = None) -> None:
        self.name, self.where, self.reason = name, where, reason
        super().__init__(
            f"cannot write results to {where} ({reason}): is the disk full or read-only? The results recorded so far "
            f"are kept; once it is writable again, finish the sweep with `{resume or f'snnsweep resume {name}'}`"
        )

    def resumed_with(self, command: str) -> StorageError:
        return StorageError(self.name, self.where, self.reason, command)


def _storage_error(name: str, engine: Engine, exc: BaseException) -> StorageError:
    where = getattr(exc, "filename", None) or engine.url.database or str(engine.url)
    return StorageError(name, str(where), error_reason(exc))


class SweepInterrupted(Interrupted):
    """Ctrl-C: the database is consistent, the sweep can be resumed."""

    what = "sweep"


@dataclass
class SweepOutcome:
    sweep: str
    sweep_id: int
    total: int
    completed: int
    failed: int
    trained_now: int
    checkpoint_dir: Path
    failures: list[str] = field(default_factory=list)


def trial_rows(spec: SweepSpec, plans: list[TrialPlan]) -> list[dict[str, Any]]:
    return [trial_row(spec.algorithm, settings_for(spec, p), p, index=p.index, key=p.key, population=p.shape_label)
            for p in plans]


def _interrupt_like(exc: BaseException) -> bool:
    """A task that died of Ctrl-C (the terminal signals Ray's workers too) is not a trial failure."""
    cause = getattr(exc, "cause", None)
    name = type(exc).__name__
    return isinstance(cause, KeyboardInterrupt) or name in ("TaskCancelledError", "KeyboardInterrupt")


def prepare(engine: Engine, spec: SweepSpec, name: str | None = None) -> tuple[int, str, list[TrialPlan]]:
    """Record the sweep and all its trials (or verify an existing one has the same spec)."""
    name = check_sweep_name(name if name is not None else default_sweep_name(spec))
    plans = expand(spec)
    sweep_id = store.create_or_verify_sweep(
        engine, name=name, kind=spec.kind, algorithm=spec.algorithm, preset=spec.preset, spec_path=spec.path,
        spec_toml=spec.source, spec_json=spec.resolved, spec_hash=spec.spec_hash, trials=trial_rows(spec, plans),
    )
    return sweep_id, name, plans


def run_sweep(
    engine: Engine, spec: SweepSpec, storage: Path, *, name: str | None = None, executor: str = "ray",
    address: str | None = None, workers: int | None = None, reporter: Reporter | None = None,
    retry_failed: bool = False, device: str | None = None, on_claimed: Callable[[], None] | None = None,
) -> SweepOutcome:
    """Record (or verify) the sweep, claim it, then train what has no result; `on_claimed` runs once the claim is ours."""
    sweep_id, name, plans = prepare(engine, spec, name)
    # released as interrupted after Ctrl-C, and after a UserError (a full disk (StorageError), a cluster that
    # cannot be joined, ...): nothing is wrong with the sweep itself, resume it once the cause is fixed; a
    # database that cannot be written keeps the claim, and the error that brought us there speaks
    with claimed(engine, sweep_id, resumable=(SweepInterrupted, UserError), release_errors=(OperationalError, OSError),
                 on_claimed=on_claimed):
        try:
            return _drive(engine, spec, storage, sweep_id, name, plans, executor, address, workers, reporter,
                          retry_failed, device)
        except KeyboardInterrupt:  # before any work was in flight (e.g. while Ray was starting)
            total, completed, failed = _counts(engine, sweep_id)
            raise SweepInterrupted(name, completed + failed, total) from None


def _counts(engine: Engine, sweep_id: int) -> tuple[int, int, int]:
    with Session(engine) as s:
        rows = dict(s.execute(select(Trial.status, func.count()).where(Trial.sweep_id == sweep_id).group_by(Trial.status)).all())
    total = sum(rows.values())
    return total, rows.get("completed", 0), rows.get("failed", 0)


def _drive(
    engine: Engine, spec: SweepSpec, storage: Path, sweep_id: int, name: str, plans: list[TrialPlan],
    executor_kind: str, address: str | None, workers: int | None, reporter: Reporter | None,
    retry_failed: bool, device: str | None,
) -> SweepOutcome:
    todo = store.todo_trials(engine, sweep_id, retry_failed)
    by_key = {p.key: p for p in plans}
    missing = [k for k in todo if k not in by_key]
    if missing:
        raise UserError(f"sweep {name!r}: the database has trials the spec does not produce ({missing[0]})")
    total, completed, failed = _counts(engine, sweep_id)
    checkpoint_dir = storage.resolve() / "checkpoints" / name
    snapshot_dir = storage.resolve() / "snapshots" / name
    outcome = SweepOutcome(name, sweep_id, total, completed, 0 if retry_failed else failed, 0, checkpoint_dir)
    if not todo:
        snapshots.assign(snapshot_dir, [])
        return outcome
    todo_plans = [by_key[k] for k in todo]
    ex: Executor = make_executor(executor_kind, address, workers, device)
    # populations that left a snapshot train again as they were, to continue from it; a cluster's workers
    # may not see this folder, so there every trial restarts from zero
    resumable = get_algorithm(spec.algorithm).resumable and ex.local
    keep = snapshots.continuable(snapshot_dir, set(todo.values())) if resumable else []
    queue = split_populations(spec, todo_plans, list(todo.values()), ex.slots, keep=keep)
    snapshots.assign(snapshot_dir, queue if resumable else [])
    in_flight: dict[str, Population] = {}
    done_now = 0

    def report() -> None:
        if reporter is not None:
            running = sum(len(p.trial_ids) for p in in_flight.values())
            fractions = ex.progress()
            partial = sum(fractions.get(label, 0.0) * len(p.trial_ids) for label, p in in_flight.items())
            reporter.update(outcome.completed, outcome.failed, running, partial)

    if reporter is not None:
        reporter.start(name, total, completed, outcome.failed)
    if isinstance(ex, InlineExecutor):
        ex.on_progress = report  # inline training blocks the loop: report from inside it
    try:
        while queue or in_flight:
            while queue and len(in_flight) < ex.slots:
                pop = queue.pop(0)
                _write(name, engine, store.mark_running, engine, sweep_id, pop.trial_ids)
                ex.submit(pop)
                in_flight[pop.label] = pop
            for pop, out in ex.wait(WAIT_S):
                in_flight.pop(pop.label, None)
                if isinstance(out, BaseException) and _interrupt_like(out):
                    raise KeyboardInterrupt
                for message in dict.fromkeys(n for o in ([] if isinstance(out, BaseException) else out)
                                             for n in o.notices):
                    show_notice(message)  # once per driver: Ray does not forward its workers' stderr
                records = trial_records(pop, out)
                _write(name, engine, store.record_results, engine, sweep_id, records, checkpoint_dir)
                if pop.snapshot is not None:  # its results are safe: the snapshot is no longer needed
                    remove_snapshot(Path(pop.snapshot))
                done_now += len(records)
                for rec in records:
                    if rec.status == "completed":
                        outcome.completed += 1
                    else:
                        outcome.failed += 1
                        outcome.failures.append(f"trial {rec.trial_id}: {rec.error}")
            report()
        snapshots.assign(snapshot_dir, [])  # every population is recorded: the folder goes
    except KeyboardInterrupt:
        ex.cancel()
        raise SweepInterrupted(name, outcome.completed + outcome.failed, total) from None
    finally:
        ex.shutdown()
        if reporter is not None:
            reporter.stop()
    outcome.trained_now = done_now
    return outcome


def _write(name: str, engine: Engine, fn: Any, *args: Any) -> None:
    """A driver write; a database or folder that cannot be written becomes one clear StorageError."""
    try:
        fn(*args)
    except (OperationalError, OSError) as exc:
        raise _storage_error(name, engine, exc) from None


def resume_spec(engine: Engine, name: str) -> SweepSpec:
    """The spec a recorded sweep was created from (its stored TOML and preset), hash-checked."""
    sweep = store.sweep_by_name(engine, name)
    spec = parse_spec(sweep.spec_toml, sweep.spec_path or f"{name}.toml", sweep.preset or None)
    if spec.spec_hash != sweep.spec_hash:
        raise UserError(
            f"sweep {name!r}: its stored spec no longer validates to the same hash (was it created by another "
            "snnsweep version?); start it again under a new --name"
        )
    return spec
