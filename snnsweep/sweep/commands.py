"""What the sweep commands of the CLI do (grid, td3, resume, sweeps, results, query), kept out of cli.py.

Each function validates its input before anything is written, prints its result, and returns the
process exit code (0; 130 after Ctrl-C). Bad input raises UserError (the CLI prints one line, exits 2).
"""
from __future__ import annotations

import csv
import dataclasses
import datetime as dt
import decimal
import itertools
import json
import math
import sys
from pathlib import Path
from typing import Any

import pandas as pd
from rich.console import Console
from rich.table import Table

from snnsweep import params
from snnsweep.agents.compiling import use_cache_under
from snnsweep.errors import UserError, echo
from snnsweep.results import connect, load_sweeps, resolve_url
from snnsweep.results.queries import QUERY_TIMEOUT_S, open_query
from snnsweep.spec import find_spec, load_spec
from snnsweep.sweep.core import (
    check_sweep_folders,
    default_sweep_name,
    preflight,
    report_interrupted,
    resume_hint,
    resume_options,
    show_dashboards,
)
from snnsweep.sweep.driver import StorageError, SweepInterrupted, resume_spec, run_sweep
from snnsweep.sweep.interrupts import sigterm_as_interrupt
from snnsweep.sweep.progress import RichReporter

QUERY_FORMATS = ("table", "csv", "json")
QUERY_TABLE_ROWS = 1000  # rows the table form of `query` shows (--limit); csv and json stream every row
EXECUTORS = ("ray", "inline")
out = Console(highlight=False)


def run_study(
    kind: str, study: str, *, preset: str | None, name: str | None, db: str | None, storage: Path,
    address: str | None, executor: str, workers: int | None, device: str | None, dashboards: Path | None,
    compile_mode: bool | None = None, population_size: int | None = None,
) -> int:
    """`grid <study>` / `td3 <env>`: validate the spec (nothing written if bad), then run or resume it."""
    spec = load_spec(find_spec(study, kind), preset)
    if spec.kind != kind:
        raise UserError(f"{spec.path} is a {spec.kind} spec; run it with `snnsweep {spec.kind} {study}`")
    return _run(spec, name=name, db=db, storage=storage, address=address, executor=executor, workers=workers,
                device=device, dashboards=dashboards, retry_failed=False, compile_mode=compile_mode,
                population_size=population_size)


def resume(
    sweep: str, *, db: str | None, storage: Path, address: str | None, executor: str, workers: int | None,
    device: str | None, dashboards: Path | None, retry_failed: bool, compile_mode: bool | None = None,
    population_size: int | None = None,
) -> int:
    """`resume <grid or td3 sweep>` from its stored spec (the CLI sends an Optuna search to
    snnsweep.optuna.commands.resume_optuna)."""
    engine = connect(db, create=False)
    try:
        spec = resume_spec(engine, sweep)
    finally:
        engine.dispose()
    return _run(spec, name=sweep, db=db, storage=storage, address=address, executor=executor, workers=workers,
                device=device, dashboards=dashboards, retry_failed=retry_failed, compile_mode=compile_mode,
                population_size=population_size)


def _run(spec: Any, *, name: str | None, db: str | None, storage: Path, address: str | None, executor: str,
         workers: int | None, device: str | None, dashboards: Path | None, retry_failed: bool,
         compile_mode: bool | None = None, population_size: int | None = None) -> int:
    params.check_option("--workers", workers)
    params.check_option("--population-size", population_size)
    if executor not in EXECUTORS:
        raise UserError(f"unknown --executor {echo(executor)}; expected one of {', '.join(EXECUTORS)}")
    label, address = preflight(name, default_sweep_name(spec), address if executor == "ray" else None, device)
    check_sweep_folders(storage, dashboards)
    if compile_mode is not None:  # --compile / --no-compile: how it runs, so the sweep's identity is unchanged
        spec = dataclasses.replace(spec, execution=dataclasses.replace(spec.execution, compile=compile_mode))
    if population_size is not None:  # likewise (HASH_FREE_EXECUTION)
        spec = dataclasses.replace(spec, execution=dataclasses.replace(spec.execution, population_size=population_size))
    sigterm_as_interrupt()
    engine = connect(db)
    err = Console(stderr=True, highlight=False)

    def options() -> list[str]:  # the words of this command that resuming it must repeat
        words = resume_options({"--dashboards": dashboards, "--address": address,
                                "--executor": executor if executor != "ray" else None, "--workers": workers,
                                "--device": device, "--population-size": population_size})
        return [*words, *([] if compile_mode is None else ["--compile" if compile_mode else "--no-compile"])]

    def on_claimed() -> None:  # this driver holds the sweep: a refusal before here was one line, and wrote no folder
        err.print(f"sweep {label}: {spec.description or spec.name} (preset {spec.preset or '-'})", soft_wrap=True)
        use_cache_under(storage)  # before Ray starts: its workers inherit the compile cache's place

    try:
        outcome = run_sweep(engine, spec, storage, name=label, executor=executor, address=address, workers=workers,
                            reporter=RichReporter(err), retry_failed=retry_failed, device=device, on_claimed=on_claimed)
    except SweepInterrupted as exc:
        return report_interrupted(err, f"interrupted: {exc.done}/{exc.total} trials have results; nothing was lost.",
                                  label, db, storage, options())
    except StorageError as exc:
        raise exc.resumed_with(resume_hint(label, db, storage, options())) from None
    finally:
        engine.dispose()
    url = resolve_url(db)
    out.print(f"sweep {outcome.sweep}: {outcome.completed} completed, {outcome.failed} failed of {outcome.total} "
              f"({outcome.trained_now} trained now)")
    for line in outcome.failures[:5]:
        out.print(f"  failed {line}")
    out.print(f"results:     {url}  (snnsweep results {outcome.sweep}; snnsweep query \"SELECT ...\")")
    out.print(f"checkpoints: {outcome.checkpoint_dir}")
    show_dashboards(out, url, outcome.sweep, dashboards)
    return 0


def _cell(v: Any) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)) or v is pd.NA or v is pd.NaT:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def print_frame(df: pd.DataFrame, title: str | None = None) -> None:
    table = Table(title=title, title_justify="left")
    for col in df.columns:
        table.add_column(str(col), justify="right" if pd.api.types.is_numeric_dtype(df[col]) else "left")
    for row in df.itertuples(index=False):
        table.add_row(*(_cell(v) for v in row))
    out.print(table)


def list_sweeps(db: str | None) -> int:
    df = load_sweeps(db)
    if df.empty:
        out.print("no sweeps yet (start one with `snnsweep grid cartpole --preset quick`)")
        return 0
    df = df.assign(created_at=df["created_at"].dt.strftime("%Y-%m-%d %H:%M"))
    print_frame(df[["sweep", "kind", "preset", "status", "trials", "completed", "failed", "pending", "created_at"]])
    return 0


def query(sql: str, db: str | None, fmt: str, limit: int | None = None, timeout: float | None = None) -> int:
    """Print one read-only statement's result. CSV and JSON are written row by row as the database sends them
    (memory stays bounded however large the result); the table shows the first `limit` rows, then says how
    many it left out. The statement stops after `timeout` seconds (None: QUERY_TIMEOUT_S; 0: no limit)."""
    if fmt not in QUERY_FORMATS:
        raise UserError(f"unknown --format {echo(fmt)}; expected one of {', '.join(QUERY_FORMATS)}")
    params.check_option("--limit", limit)
    params.check_option("--timeout", timeout)
    limit = limit or QUERY_TABLE_ROWS
    with open_query(db, sql, QUERY_TIMEOUT_S if timeout is None else timeout) as result:
        if fmt == "csv":
            writer = csv.writer(sys.stdout, lineterminator="\n")
            writer.writerow(result.columns)
            writer.writerows(result.rows)
        elif fmt == "json":
            _write_json(result.columns, result.rows)
        else:
            shown = list(itertools.islice(result.rows, limit))
            left = sum(1 for _ in result.rows)  # counted as they stream past, not kept
            print_frame(pd.DataFrame.from_records(shown, columns=result.columns))
            if left:
                out.print(f"... {left:,} more rows not shown (the table shows the first {limit:,}: --limit N, or "
                          "--format csv / json for every row)", soft_wrap=True)
    return 0


def _write_json(columns: list[str], rows: Any) -> None:
    """A JSON array of one object per row, written as the rows come; NaN and inf become null (JSON has neither)."""

    def plain(v: Any) -> Any:
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, (dt.date, dt.time)):
            return v.isoformat()
        if isinstance(v, (bytes, memoryview)):
            return bytes(v).hex()
        if isinstance(v, decimal.Decimal):  # PostgreSQL numeric
            return float(v)
        return v if isinstance(v, (str, int, float, bool, type(None))) else str(v)  # UUID, intervals, ...

    sys.stdout.write("[")
    for i, row in enumerate(rows):
        sys.stdout.write(("," if i else "") + json.dumps({c: plain(v) for c, v in zip(columns, row)}))
    sys.stdout.write("]\n")
