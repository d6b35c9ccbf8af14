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
import shlex
import signal
import sys
from pathlib import Path
from typing import Any

import pandas as pd
from rich.console import Console
from rich.table import Table

from snnsweep import params
from snnsweep.errors import UserError, echo

EXIT_INTERRUPTED = 130
QUERY_FORMATS = ("table", "csv", "json")
QUERY_TABLE_ROWS = 1000  # rows the table form of `query` shows (--limit); csv and json stream every row
EXECUTORS = ("ray", "inline")
out = Console(highlight=False)


def _sigterm_as_interrupt() -> None:
    """`kill` stops a sweep as cleanly as Ctrl-C does."""

    def handler(signum: int, frame: Any) -> None:  # noqa: ARG001
        raise KeyboardInterrupt

    if signal.getsignal(signal.SIGTERM) in (signal.SIG_DFL, None):
        signal.signal(signal.SIGTERM, handler)


def _resume_hint(name: str, db: str | None, storage: Path) -> str:
    parts = ["snnsweep", "resume", name]
    if db:
        parts += ["--db", db]
    if str(storage) != "storage":
        parts += ["--storage", str(storage)]
    return " ".join(shlex.quote(p) for p in parts)


def run_study(
    kind: str, study: str, *, preset: str | None, name: str | None, db: str | None, storage: Path,
    address: str | None, executor: str, workers: int | None, device: str | None, dashboards: Path | None,
    compile_mode: bool | None = None,
) -> int:
    """`grid <study>` / `td3 <env>`: validate the spec (nothing written if bad), then run or resume it."""
    from snnsweep.spec import find_spec, load_spec

    spec = load_spec(find_spec(study, kind), preset)
    if spec.kind != kind:
        raise UserError(f"{spec.path} is a {spec.kind} spec; run it with `snnsweep {spec.kind} {study}`")
    return _run(spec, name=name, db=db, storage=storage, address=address, executor=executor, workers=workers,
                device=device, dashboards=dashboards, retry_failed=False, compile_mode=compile_mode)


def resume(
    sweep: str, *, db: str | None, storage: Path, address: str | None, executor: str, workers: int | None,
    device: str | None, dashboards: Path | None, retry_failed: bool, compile_mode: bool | None = None,
) -> int:
    from snnsweep.results import connect
    from snnsweep.sweep.driver import resume_spec
    from snnsweep.sweep.optuna_commands import is_optuna_sweep, resume_optuna

    if is_optuna_sweep(sweep, db):  # an Optuna search continues its study (snnsweep.sweep.optuna_search)
        return resume_optuna(sweep, trials=None, db=db, storage=storage, address=address, device=device,
                             dashboards=dashboards)
    engine = connect(db, create=False)
    try:
        spec = resume_spec(engine, sweep)
    finally:
        engine.dispose()
    return _run(spec, name=sweep, db=db, storage=storage, address=address, executor=executor, workers=workers,
                device=device, dashboards=dashboards, retry_failed=retry_failed, compile_mode=compile_mode)


def _run(spec: Any, *, name: str | None, db: str | None, storage: Path, address: str | None, executor: str,
         workers: int | None, device: str | None, dashboards: Path | None, retry_failed: bool,
         compile_mode: bool | None = None) -> int:
    from snnsweep.agents.compiling import use_cache_under
    from snnsweep.results import connect, resolve_url
    from snnsweep.sweep.driver import SweepInterrupted, default_sweep_name, run_sweep
    from snnsweep.sweep.progress import RichReporter

    params.check_option("--workers", workers)
    if executor not in EXECUTORS:
        raise UserError(f"unknown --executor {echo(executor)}; expected one of {', '.join(EXECUTORS)}")
    label, address = preflight(name, default_sweep_name(spec), address if executor == "ray" else None, device)
    if compile_mode is not None:  # --compile / --no-compile: how it runs, so the sweep's identity is unchanged
        spec = dataclasses.replace(spec, execution=dataclasses.replace(spec.execution, compile=compile_mode))
    _sigterm_as_interrupt()
    engine = connect(db)
    err = Console(stderr=True, highlight=False)

    def on_claimed() -> None:  # this driver holds the sweep: a refusal before here was one line, and wrote no folder
        err.print(f"sweep {label}: {spec.description or spec.name} (preset {spec.preset or '-'})", soft_wrap=True)
        use_cache_under(storage)  # before Ray starts: its workers inherit the compile cache's place

    try:
        outcome = run_sweep(engine, spec, storage, name=label, executor=executor, address=address, workers=workers,
                            reporter=RichReporter(err), retry_failed=retry_failed, device=device, on_claimed=on_claimed)
    except SweepInterrupted as exc:
        err.print(f"interrupted: {exc.done}/{exc.total} trials have results; nothing was lost.")
        err.print(f"resume with: {_resume_hint(label, db, storage)}")
        return EXIT_INTERRUPTED
    finally:
        engine.dispose()
    url = resolve_url(db)
    out.print(f"sweep {outcome.sweep}: {outcome.completed} completed, {outcome.failed} failed of {outcome.total} "
              f"({outcome.trained_now} trained now)")
    for line in outcome.failures[:5]:
        out.print(f"  failed {line}")
    out.print(f"results:     {url}  (snnsweep results {outcome.sweep}; snnsweep query \"SELECT ...\")")
    out.print(f"checkpoints: {outcome.checkpoint_dir}")
    page = _render_dashboards(url, outcome.sweep, dashboards)
    if page is not None:
        out.print(f"dashboards:  {page}")
    return 0


def preflight(name: str | None, default_name: str, address: str | None, device: str | None) -> tuple[str, str | None]:
    """What a sweep or search command checks before it opens the database (nothing is written if one fails):
    the sweep name (`--name ""` is refused, not the default), the torch device, and the cluster address
    (--address or $RAY_ADDRESS; bounded by CONNECT_TIMEOUT_S). Returns (sweep name, cluster address or None)."""
    from snnsweep.spec import check_sweep_name
    from snnsweep.sweep.executors import check_address, check_device

    label = check_sweep_name(name if name is not None else default_name)
    check_device(device, local=not address)
    return label, check_address(address) if address else None


def _render_dashboards(url: str, sweep: str, out_dir: Path | None) -> Path | None:
    """Render the sweep's dashboards when the dashboards package offers render_sweep; never fail the sweep."""
    try:
        from snnsweep.dashboards import render_sweep
    except ImportError:
        return None
    try:
        return Path(render_sweep(url, sweep, out_dir or Path("dashboards")))
    except KeyboardInterrupt:
        print("dashboards: rendering interrupted (run `snnsweep report` to render them)", file=sys.stderr)
    except Exception as exc:  # the results are safe in the database; say what went wrong
        print(f"warning: dashboards not rendered: {type(exc).__name__}: {exc}", file=sys.stderr)
    return None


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
    from snnsweep.results import load_sweeps

    df = load_sweeps(db)
    if df.empty:
        out.print("no sweeps yet (start one with `snnsweep grid cartpole --preset quick`)")
        return 0
    df = df.assign(created_at=df["created_at"].dt.strftime("%Y-%m-%d %H:%M"))
    print_frame(df[["sweep", "kind", "preset", "status", "trials", "completed", "failed", "pending", "created_at"]])
    return 0


def query(sql: str, db: str | None, fmt: str, limit: int | None = None) -> int:
    """Print one read-only statement's result. CSV and JSON are written row by row as the database sends them
    (memory stays bounded however large the result); the table shows the first `limit` rows, then says how
    many it left out."""
    from snnsweep.results.queries import open_query

    if fmt not in QUERY_FORMATS:
        raise UserError(f"unknown --format {echo(fmt)}; expected one of {', '.join(QUERY_FORMATS)}")
    params.check_option("--limit", limit)
    limit = limit or QUERY_TABLE_ROWS
    with open_query(db, sql) as result:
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
