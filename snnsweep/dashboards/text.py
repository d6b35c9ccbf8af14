"""`snnsweep results` and `snnsweep sweeps`: a sweep's results (or the list of sweeps) as text, for a
person at a terminal or for a script.

The tables are the ones the dashboards show first (for grids Table 1, then the emulator, then the best
configurations; the variants of a TD3 study; an Optuna study's trials), summaries before the long
table so that `results | head` starts with Table 1. Firing rates are percent (`*_pct` columns), as on
the pages. `--format table` draws boxed tables at a terminal and plain aligned columns, every column
at full width, when the output is a file or a pipe, with the same decimals per kind of value
everywhere (returns and percentages 2, retention 3, parameters as given); `csv` writes ONE table
(`--table NAME`, default `best`) that a program reads as it is; `json` one object of all tables (or
the one named).
"""
from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass
from typing import Any, TextIO

import pandas as pd

from snnsweep.errors import UserError

FORMATS = ("table", "csv", "json")


@dataclass
class ResultTable:
    name: str  # key in csv/json output
    title: str
    frame: pd.DataFrame


def sweep_tables(trials: pd.DataFrame, top: int) -> list[ResultTable]:
    """The tables of a grid or TD3 sweep (pure: a load_trials frame in, frames out)."""
    from snnsweep.results import best_configurations, crossing_counts, emulator_summary, variant_summary

    best = best_configurations(trials, top)
    if best.empty:
        return []
    out = []
    if (trials["network"] == "snn").any() and trials["variant"].nunique() == 1:  # a membrane grid
        out.append(ResultTable("crossings", "reward threshold crossings per simulation time and encoding (Table 1)",
                               crossing_counts(trials)))
    if trials["variant"].nunique() > 1:
        out.append(ResultTable("variants", "per variant (mean over seeds)", percent_rates(variant_summary(trials))))
    emulated = emulator_summary(trials)
    if not emulated.empty:
        out.append(ResultTable("emulator", "neuromorphic emulator: float vs emulated return, retention, energy per "
                                           "inference (estimates)", emulated))
    out.append(ResultTable("best", f"best configurations (top {top})", percent_rates(best)))
    return out


RATE_COLUMNS = ("firing_rate_l1", "firing_rate_l2")


def percent_rates(frame: pd.DataFrame) -> pd.DataFrame:
    """Firing rates (fractions of neuron-steps in the database) as percent, named so: the pages' unit."""
    out = frame.copy()
    for c in RATE_COLUMNS:
        if c in out:
            out[c] = (100.0 * pd.to_numeric(out[c], errors="coerce")).round(10)  # 10.8, not 10.800000000000002
    return out.rename(columns={c: f"{c}_pct" for c in RATE_COLUMNS})


def optuna_tables(sweep: str, db: str | None, top: int) -> tuple[str, list[ResultTable]]:
    """An Optuna search: its summary, its trials best first (Optuna's number and our row ids), its Pareto front."""
    from snnsweep.optuna.commands import study_frame
    from snnsweep.optuna.study import load_study, spec_of_sweep, summarize_study
    from snnsweep.results import connect_readonly, resolve_url

    engine = connect_readonly(db)
    try:
        spec = spec_of_sweep(engine, sweep)
    finally:
        engine.dispose()
    url = resolve_url(db)
    study = load_study(url, sweep)
    o = summarize_study(study, spec, sweep, url, 0, None)
    header = f"search {sweep}: {o.completed} complete, {o.pruned} pruned, {o.failed} failed of {o.total} trials"
    tables = []
    if o.best is not None:
        best = {"trial": o.best["number"], spec.objectives[0]: o.best["value"], **o.best["params"]}
        tables.append(ResultTable("best", "best trial", pd.DataFrame([best])))
    rows = study_frame(study, spec)
    if rows:
        tables.append(ResultTable("trials", f"trials by {spec.objectives[0]} (top {top})", pd.DataFrame(rows[:top])))
    if o.pareto:
        front = [{"trial": t["number"], **dict(zip(spec.objectives, t["values"])), **t["params"]} for t in o.pareto]
        tables.append(ResultTable("pareto", "Pareto front", pd.DataFrame(front)))
    return header, tables


def collect(sweep: str, db: str | None, top: int) -> tuple[str, list[ResultTable]]:
    from snnsweep.optuna.commands import is_optuna_sweep
    from snnsweep.results import load_trials

    if is_optuna_sweep(sweep, db):
        return optuna_tables(sweep, db, top)
    trials = load_trials(db, sweep)
    counts = trials["status"].value_counts().to_dict()
    header = f"sweep {sweep}: {len(trials)} trials, " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items()))
    return header, sweep_tables(trials, top)


PARAMETERS = ("alpha", "beta", "threshold", "sigma", "lr", "value")  # shown as given: 0.05 stays 0.05


def _cell(v: Any, column: str = "") -> str:
    """One value as text: the same decimals for a kind of value wherever it appears."""
    if v is None or v is pd.NA or v is pd.NaT or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if isinstance(v, float):
        if column in PARAMETERS:
            return f"{v:g}"
        return f"{v:.3f}" if column.startswith("retention") else f"{v:.2f}"
    return str(v)


def plain_table(frame: pd.DataFrame) -> str:
    """Aligned columns at full width: numbers right, text left, '-' for missing."""
    cols = [str(c) for c in frame.columns]
    cells = [[_cell(v, c) for v, c in zip(row, cols)] for row in frame.itertuples(index=False)]
    numeric = [pd.api.types.is_numeric_dtype(frame[c]) for c in frame.columns]
    widths = [max([len(c)] + [len(r[i]) for r in cells]) for i, c in enumerate(cols)]

    def line(values: list[str]) -> str:
        return "  ".join(v.rjust(w) if num else v.ljust(w) for v, w, num in zip(values, widths, numeric)).rstrip()

    return "\n".join([line(cols), line(["-" * w for w in widths])] + [line(r) for r in cells])


def _json_value(v: Any) -> Any:
    if v is None or v is pd.NA or v is pd.NaT or (isinstance(v, float) and math.isnan(v)):
        return None
    if hasattr(v, "item"):  # numpy scalars
        return v.item()
    if isinstance(v, pd.Timestamp):
        return v.isoformat()
    return v


def write(header: str, tables: list[ResultTable], fmt: str, stream: TextIO, terminal: bool) -> None:
    """`tables` in `fmt`; csv writes exactly one table (the caller picks it) and no summary line."""
    if fmt == "json":
        doc = {"summary": header, "tables": {t.name: {"title": t.title, "rows": [
            {str(k): _json_value(v) for k, v in zip(t.frame.columns, row)} for row in t.frame.itertuples(index=False)]}
            for t in tables}}
        stream.write(json.dumps(doc, indent=1) + "\n")
    elif fmt == "csv":
        for t in tables:
            stream.write(t.frame.to_csv(index=False))
    elif terminal:
        from rich.console import Console
        from rich.table import Table

        console = Console(file=stream, highlight=False)
        console.print(header)
        for t in tables:
            table = Table(title=t.title, title_justify="left")
            for col in t.frame.columns:
                table.add_column(str(col), justify="right" if pd.api.types.is_numeric_dtype(t.frame[col]) else "left")
            cols = [str(c) for c in t.frame.columns]
            for row in t.frame.itertuples(index=False):
                table.add_row(*(_cell(v, c) for v, c in zip(row, cols)))
            console.print(table)
        if not tables:
            console.print("no completed trials yet")
    else:
        parts = [header] + [f"\n{t.title}\n{plain_table(t.frame)}" for t in tables]
        stream.write("\n".join(parts) + ("\nno completed trials yet" if not tables else "") + "\n")


DEFAULT_CSV_TABLE = "best"  # every kind of sweep has it


def pick_table(tables: list[ResultTable], name: str | None, fmt: str) -> list[ResultTable]:
    """The table named by --table (csv: one table per call, `best` unless named); UserError naming the
    sweep's tables if it has none of that name."""
    if name is None and fmt != "csv":
        return tables
    name = name or DEFAULT_CSV_TABLE
    hit = [t for t in tables if t.name == name]
    if not hit:
        known = ", ".join(t.name for t in tables) or "none (no completed trials yet)"
        raise UserError(f"no table {name!r} for this sweep; its tables: {known}")
    return hit


def show_results(sweep: str, db: str | None, top: int = 10, fmt: str = "table", stream: TextIO | None = None,
                 table: str | None = None) -> int:
    """Print a sweep's results in `fmt` (`table`: only that one); exit code 0."""
    if fmt not in FORMATS:
        raise UserError(f"unknown --format {fmt!r}; expected one of {', '.join(FORMATS)}")
    stream = stream or sys.stdout
    header, tables = collect(sweep, db, top)
    write(header, pick_table(tables, table, fmt), fmt, stream, terminal=stream.isatty())
    return 0


SWEEP_COLUMNS = ["sweep", "kind", "preset", "status", "trials", "completed", "failed", "pending", "created_at"]


def show_sweeps(db: str | None, fmt: str = "table", stream: TextIO | None = None) -> int:
    """`snnsweep sweeps`: every recorded sweep with status and counts, in `fmt` (csv: one table)."""
    from snnsweep.results import load_sweeps

    if fmt not in FORMATS:
        raise UserError(f"unknown --format {fmt!r}; expected one of {', '.join(FORMATS)}")
    stream = stream or sys.stdout
    df = load_sweeps(db)
    if df.empty and fmt == "table":
        stream.write("no sweeps yet (start one with `snnsweep grid cartpole --preset quick`)\n")
        return 0
    df = df.assign(created_at=df["created_at"].dt.strftime("%Y-%m-%d %H:%M:%S"))[SWEEP_COLUMNS]
    if fmt == "table" and not stream.isatty():  # a pipe or a file: the columns alone, every one whole
        stream.write(plain_table(df) + "\n")
        return 0
    write(f"{len(df)} sweep(s)", [ResultTable("sweeps", "recorded sweeps", df)], fmt, stream,
          terminal=stream.isatty())
    return 0
