"""Reading results: pandas frames for the common questions, and user SQL on a read-only connection.

Column names of `load_trials` are a contract with the dashboards: alpha, beta, threshold, sim_time,
encoding, sigma, timing, seed, algorithm, env_id, variant, network, status, metric, solved,
episodes_to_solve, firing_rate_l1, firing_rate_l2, returns (list), extra (dict), trial_id, sweep.
"""
from __future__ import annotations

import contextlib
import itertools
import signal
import sqlite3
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import pandas as pd
from sqlalchemy import Engine, func, select
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import Session

from snnsweep.errors import UserError, error_reason
from snnsweep.results.engine import connect, connect_readonly
from snnsweep.results.schema import EmulatorScore, Sweep, Trial
from snnsweep.results.store import sweep_by_name

PARAMETERS = ["alpha", "beta", "threshold", "sim_time", "encoding", "sigma", "timing", "seed",
              "algorithm", "env_id", "variant", "network", "budget", "budget_unit"]
OUTCOMES = ["status", "error", "metric", "solved", "episodes_to_solve", "firing_rate_l1", "firing_rate_l2",
            "firing_rates", "returns", "extra", "wall_time_s", "env_steps", "host", "attempts",
            "started_at", "finished_at", "checkpoint_path", "checkpoint_sha256"]
TRIAL_COLUMNS = ["trial_id", "sweep", "index", "key", "population", *PARAMETERS, *OUTCOMES,
                 "emulator_retention", "emulator"]


def _engine(db: Engine | str | None) -> tuple[Engine, bool]:
    if isinstance(db, Engine):
        return db, False
    return connect(db, create=False), True


def load_trials(db: Engine | str | None, sweep: str) -> pd.DataFrame:
    """One row per trial of `sweep`, every parameter and outcome a column (see TRIAL_COLUMNS)."""
    engine, owned = _engine(db)
    try:
        sw = sweep_by_name(engine, sweep)
        with Session(engine) as s:
            rows = s.execute(
                select(Trial, EmulatorScore).outerjoin(EmulatorScore, EmulatorScore.trial_id == Trial.id)
                .where(Trial.sweep_id == sw.id).order_by(Trial.index)
            ).all()
            records = []
            for t, e in rows:
                rec: dict[str, Any] = {"trial_id": t.id, "sweep": sw.name, "index": t.index, "key": t.key,
                                       "population": t.population}
                for col in PARAMETERS + OUTCOMES:
                    rec[col] = getattr(t, col)
                rec["returns"] = list(t.returns or [])
                rec["firing_rates"] = list(t.firing_rates or [])
                rec["extra"] = dict(t.extra or {})
                rec["emulator_retention"] = e.retention if e is not None else None
                rec["emulator"] = dict(e.scores) if e is not None else None
                records.append(rec)
    finally:
        if owned:
            engine.dispose()
    return trials_frame(records)


def trials_frame(records: list[dict[str, Any]]) -> pd.DataFrame:
    """The frame `load_trials` returns, from one plain dict per trial (also how exports read back)."""
    df = pd.DataFrame.from_records(records, columns=TRIAL_COLUMNS)
    for col in ("alpha", "beta", "threshold", "sigma", "metric", "firing_rate_l1", "firing_rate_l2", "emulator_retention"):
        df[col] = pd.to_numeric(df[col], errors="coerce").astype("float64")
    for col in ("sim_time", "episodes_to_solve", "env_steps"):
        df[col] = df[col].astype("Int64")
    df["solved"] = df["solved"].astype("boolean")
    return df


def load_sweeps(db: Engine | str | None) -> pd.DataFrame:
    """One row per sweep: identity, status, timestamps and trial counts by status."""
    engine, owned = _engine(db)
    try:
        with Session(engine) as s:
            counts: dict[int, dict[str, int]] = {}
            for sid, status, n in s.execute(
                select(Trial.sweep_id, Trial.status, func.count()).group_by(Trial.sweep_id, Trial.status)
            ):
                counts.setdefault(sid, {})[status] = n
            records = []
            for sw in s.scalars(select(Sweep).order_by(Sweep.created_at)):
                c = counts.get(sw.id, {})
                records.append({
                    "sweep": sw.name, "kind": sw.kind, "algorithm": sw.algorithm, "preset": sw.preset,
                    "status": sw.status, "trials": sw.n_trials, "completed": c.get("completed", 0),
                    "failed": c.get("failed", 0), "running": c.get("running", 0), "pending": c.get("pending", 0),
                    "created_at": sw.created_at, "started_at": sw.started_at, "finished_at": sw.finished_at,
                    "version": sw.version, "spec_hash": sw.spec_hash,
                })
    finally:
        if owned:
            engine.dispose()
    return pd.DataFrame.from_records(records, columns=[
        "sweep", "kind", "algorithm", "preset", "status", "trials", "completed", "failed", "running", "pending",
        "created_at", "started_at", "finished_at", "version", "spec_hash"])


def best_configurations(trials: pd.DataFrame, n: int = 10) -> pd.DataFrame:
    """The best completed trials: highest metric, then fastest to solve, then fewest spikes (the paper's tie-break)."""
    done = trials[trials["status"] == "completed"].copy()
    done["_speed"] = done["episodes_to_solve"].astype("Float64").fillna(float("inf"))
    done["_spikes"] = done[["firing_rate_l1", "firing_rate_l2"]].sum(axis=1, min_count=1).fillna(0.0)
    done = done.sort_values(["metric", "_speed", "_spikes"], ascending=[False, True, True], na_position="last")
    params = [c for c in ["variant", "alpha", "beta", "threshold", "sigma", "sim_time", "encoding", "timing", "seed"]
              if trials[c].nunique(dropna=False) > 1]  # what varies across the sweep
    cols = ["trial_id", *params, "metric", "solved", "episodes_to_solve", "firing_rate_l1", "firing_rate_l2"]
    return done[cols].head(n).reset_index(drop=True)


def crossing_counts(trials: pd.DataFrame) -> pd.DataFrame:
    """Table 1: per simulation time x encoding (x timing), how many parameter combinations solved the task."""
    spiking = trials[(trials["network"] == "snn") & trials["status"].isin(["completed", "failed"])]
    keys = ["sim_time", "encoding"] + (["timing"] if spiking["timing"].nunique() > 1 else [])
    g = spiking.groupby(keys, dropna=False)
    out = pd.DataFrame({
        "trials": g.size(),
        "solved": g["solved"].apply(lambda s: int(s.fillna(False).astype(bool).sum())),
        "mean_metric": g["metric"].mean(),
    }).reset_index()
    out["percent_solved"] = 100.0 * out["solved"] / out["trials"]
    return out


def variant_summary(trials: pd.DataFrame) -> pd.DataFrame:
    """TD3 sweeps: per variant, the seeds' mean and std of the metric and the mean firing rates."""
    done = trials[trials["status"] == "completed"]
    g = done.groupby("variant", sort=False)
    return pd.DataFrame({
        "seeds": g.size(), "metric_mean": g["metric"].mean(), "metric_std": g["metric"].std(ddof=1),
        "firing_rate_l1": g["firing_rate_l1"].mean(), "firing_rate_l2": g["firing_rate_l2"].mean(),
    }).reset_index()


EMULATOR_KEYS = ("timing", "sim_time", "encoding")  # a grid's shapes


def emulator_summary(trials: pd.DataFrame, keys: Sequence[str] = EMULATOR_KEYS) -> pd.DataFrame:
    """Emulator scores per `keys` (default timing x simulation time x encoding): float vs emulated return,
    retention, energy.

    Energy figures are estimates from the per-operation table in snnsweep/emulator/energy.py.
    """
    scored = trials[trials["emulator"].notna()]
    if scored.empty:
        return pd.DataFrame()
    fields = ("float_return_mean", "emulated_return_mean", "energy_total_nj", "energy_ann_nj")
    scores = pd.DataFrame([{f: (e or {}).get(f) for f in fields} for e in scored["emulator"]], index=scored.index)
    frame = pd.concat([scored[[*keys, "emulator_retention"]], scores], axis=1)
    g = frame.groupby(list(keys), dropna=False)
    return pd.DataFrame({
        "scored": g.size(),
        "float_return": g["float_return_mean"].mean(),
        "emulated_return": g["emulated_return_mean"].mean(),
        "retention_mean": g["emulator_retention"].mean(),
        "retention_min": g["emulator_retention"].min(),
        "energy_nj_est": g["energy_total_nj"].mean(),
        "ann_energy_nj_est": g["energy_ann_nj"].mean(),
    }).reset_index()


QUERY_BATCH = 1000  # rows fetched from the database at a time: memory stays bounded however large the result


@dataclass
class QueryResult:
    """A user statement's result: its column names, and its rows as they come (never all in memory)."""

    columns: list[str]
    rows: Iterator[tuple[Any, ...]]


QUERY_TIMEOUT_S = 60.0  # `query --timeout` default: a runaway statement (a recursive CTE, a cross join) ends
PROGRESS_EVERY = 10_000  # SQLite virtual-machine steps between looks at Ctrl-C and the clock (well under 1 ms)


class _Stopper:
    """Ends a SQLite statement on Ctrl-C at once and after `timeout` seconds (None: no limit).

    SQLite runs a statement inside one C call, where Python's Ctrl-C handler cannot run; its progress
    handler calls back here every PROGRESS_EVERY steps and aborts the statement ("interrupted"), which
    `reason` then turns into KeyboardInterrupt or the one line naming the time limit.
    """

    def __init__(self, timeout: float | None) -> None:
        self.timeout, self.interrupted = timeout, False
        self.deadline = time.monotonic() + timeout if timeout else None

    def __call__(self) -> int:
        return int(self.interrupted or (self.deadline is not None and time.monotonic() > self.deadline))

    def on_sigint(self, _signum: int, _frame: object) -> None:
        self.interrupted = True  # a statement in progress aborts at its next callback
        raise KeyboardInterrupt  # outside a statement (printing rows): the usual Ctrl-C

    def reason(self) -> BaseException | None:
        if self.interrupted:
            return KeyboardInterrupt()
        if self.deadline is not None and time.monotonic() > self.deadline:
            return _timed_out(self.timeout)
        return None


def _timed_out(timeout: float | None) -> UserError:
    return UserError(f"query stopped: it ran longer than --timeout {timeout:g} s (--timeout 0: no limit)")


@contextlib.contextmanager
def _sqlite_stopper(dbapi_conn: sqlite3.Connection, timeout: float | None) -> Iterator[_Stopper]:
    stopper = _Stopper(timeout)
    dbapi_conn.set_progress_handler(stopper, PROGRESS_EVERY)
    main = threading.current_thread() is threading.main_thread()  # signal handlers live in the main thread only
    previous = signal.signal(signal.SIGINT, stopper.on_sigint) if main else None
    try:
        yield stopper
    finally:
        if main:
            signal.signal(signal.SIGINT, previous)
        dbapi_conn.set_progress_handler(None, 0)


@contextlib.contextmanager
def open_query(db: str | None, sql: str, timeout: float | None = QUERY_TIMEOUT_S) -> Iterator[QueryResult]:
    """Run one user statement on a read-only connection; its rows stream from the database as they are read
    (SQLite: fetchmany; PostgreSQL: psycopg's single-row mode). Writing is refused, and a database error,
    raised running the statement or while reading its rows, is one UserError line. The statement stops
    after `timeout` seconds (None or 0: no limit; PostgreSQL: statement_timeout) and, on SQLite, at Ctrl-C."""
    engine = connect_readonly(db)
    errors = (sqlite3.Error, DBAPIError, engine.dialect.loaded_dbapi.Error)  # the raw cursor raises the driver's own
    try:
        with engine.connect() as conn, contextlib.ExitStack() as stack:
            raw = conn.connection.driver_connection
            stopper = stack.enter_context(_sqlite_stopper(raw, timeout)) if isinstance(raw, sqlite3.Connection) \
                else None
            if stopper is None and timeout:  # PostgreSQL ends the statement itself (SET is allowed read-only)
                conn.exec_driver_sql(f"SET statement_timeout = {max(1, round(timeout * 1000))}")
            cur = raw.cursor()
            try:
                if hasattr(cur, "stream"):  # psycopg 3: a plain execute would buffer the whole result client-side
                    stream = cur.stream(sql)
                    rows: Iterator[tuple[Any, ...]] = itertools.chain(list(itertools.islice(stream, 1)), stream)
                else:
                    cur.execute(sql)
                    rows = _batches(cur)
                columns = [d[0] for d in cur.description] if cur.description else []
            except errors as exc:
                raise _query_error(exc, stopper, timeout) from None
            try:
                yield QueryResult(columns, _guarded(rows if columns else iter(()), errors, stopper, timeout))
            finally:
                cur.close()
    finally:
        engine.dispose()


def _batches(cur: Any) -> Iterator[tuple[Any, ...]]:
    while batch := cur.fetchmany(QUERY_BATCH):
        yield from batch


def _guarded(rows: Iterator[tuple[Any, ...]], errors: tuple[type[BaseException], ...], stopper: _Stopper | None,
             timeout: float | None) -> Iterator[tuple[Any, ...]]:
    try:
        yield from rows
    except errors as exc:
        raise _query_error(exc, stopper, timeout) from None


def _query_error(exc: BaseException, stopper: _Stopper | None = None, timeout: float | None = None) -> BaseException:
    """The one line for a failed statement; KeyboardInterrupt when Ctrl-C stopped it."""
    if stopper is not None and (reason := stopper.reason()) is not None:
        return reason
    if timeout and "statement timeout" in str(exc):  # PostgreSQL's QueryCanceled
        return _timed_out(timeout)
    msg = error_reason(exc)
    if "readonly" in msg or "read-only" in msg or "not authorized" in msg or "query_only" in msg:
        return UserError(f"query refused: the results database is opened read-only ({msg})")
    return UserError(f"query failed: {msg}")


def run_query(db: str | None, sql: str) -> pd.DataFrame:
    """One user statement's whole result as a frame, for results that fit in memory (`query` streams instead)."""
    with open_query(db, sql) as result:
        return pd.DataFrame.from_records(list(result.rows), columns=result.columns)
