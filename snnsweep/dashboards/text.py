"""`snnsweep results`: a sweep's results as text, for a person at a terminal or for a script.

The tables are the ones the dashboards show first (best configurations; Table 1 for grids; the
variants of a TD3 study; the emulator; an Optuna study's trials). `--format table` draws them as
boxed tables at a terminal and as plain aligned columns, every column at full width, when the
output is a file or a pipe (a terminal-width table cut every column to a few letters there);
`csv` writes a `# <summary>` line, then each table as CSV under a `# <name>: <title>` line (read one
with pandas.read_csv(..., comment="#") after splitting on blank lines), `json` one object of them all.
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
    out = [ResultTable("best", f"best configurations (top {top})", best)]
    if (trials["network"] == "snn").any() and trials["variant"].nunique() == 1:  # a membrane grid
        out.append(ResultTable("crossings", "reward threshold crossings per simulation time and encoding (Table 1)",
                               crossing_counts(trials)))
    if trials["variant"].nunique() > 1:
        out.append(ResultTable("variants", "per variant (mean over seeds)", variant_summary(trials)))
    emulated = emulator_summary(trials)
    if not emulated.empty:
        out.append(ResultTable("emulator", "neuromorphic emulator: float vs emulated return, retention, energy per "
                                           "inference (estimates)", emulated))
    return out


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


def _cell(v: Any) -> str:
    if v is None or v is pd.NA or v is pd.NaT or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def plain_table(frame: pd.DataFrame) -> str:
    """Aligned columns at full width: numbers right, text left, '-' for missing."""
    cols = [str(c) for c in frame.columns]
    cells = [[_cell(v) for v in row] for row in frame.itertuples(index=False)]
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
    if fmt == "json":
        doc = {"summary": header, "tables": {t.name: {"title": t.title, "rows": [
            {str(k): _json_value(v) for k, v in zip(t.frame.columns, row)} for row in t.frame.itertuples(index=False)]}
            for t in tables}}
        stream.write(json.dumps(doc, indent=1) + "\n")
    elif fmt == "csv":
        stream.write(f"# {header}\n")
        for t in tables:
            stream.write(f"\n# {t.name}: {t.title}\n" + t.frame.to_csv(index=False))
    elif terminal:
        from rich.console import Console
        from rich.table import Table

        console = Console(file=stream, highlight=False)
        console.print(header)
        for t in tables:
            table = Table(title=t.title, title_justify="left")
            for col in t.frame.columns:
                table.add_column(str(col), justify="right" if pd.api.types.is_numeric_dtype(t.frame[col]) else "left")
            for row in t.frame.itertuples(index=False):
                table.add_row(*(_cell(v) for v in row))
            console.print(table)
        if not tables:
            console.print("no completed trials yet")
    else:
        parts = [header] + [f"\n{t.title}\n{plain_table(t.frame)}" for t in tables]
        stream.write("\n".join(parts) + ("\nno completed trials yet" if not tables else "") + "\n")


def show_results(sweep: str, db: str | None, top: int = 10, fmt: str = "table", stream: TextIO | None = None) -> int:
    """Print a sweep's results in `fmt`; exit code 0."""
    if fmt not in FORMATS:
        raise UserError(f"unknown --format {fmt!r}; expected one of {', '.join(FORMATS)}")
    stream = stream or sys.stdout
    header, tables = collect(sweep, db, top)
    write(header, tables, fmt, stream, terminal=stream.isatty())
    return 0
