"""What `snnsweep optuna` (and `results` / `resume` for optuna sweeps) do, kept out of cli.py.

Validates everything before anything is written, shows live progress (trials done, pruned, failed,
running, best so far), prints the best configuration or the Pareto front, where the study is, and
how to open it in optuna-dashboard. Returns the exit code (0; 130 after Ctrl-C).
"""
from __future__ import annotations

import math
import shlex
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table
from sqlalchemy import select

from snnsweep.errors import UserError
from snnsweep.optuna.spec import load_optuna_spec
from snnsweep.results import connect, connect_readonly, resolve_url
from snnsweep.results.schema import Sweep
from snnsweep.sweep.core import (
    check_sweep_folders,
    default_sweep_name,
    preflight,
    report_interrupted,
    resume_options,
    show_dashboards,
)
from snnsweep.sweep.interrupts import sigterm_as_interrupt

out = Console(highlight=False)


class SearchProgress:
    """Implements snnsweep.optuna.recorder.SearchReporter on the terminal (rich); `header` is printed when the search starts
    (after the sweep is claimed and Ray is up, so that a refusal before it is one line on its own)."""

    def __init__(self, console: Console | None = None, header: str | None = None) -> None:
        self.console = console or Console(stderr=True, highlight=False)
        self.header = header
        self.progress: Progress | None = None
        self.task: Any = None

    def start(self, sweep: str, total: int, done: int) -> None:
        if self.header is not None:
            self.console.print(self.header, soft_wrap=True)
            self.header = None
        self.progress = Progress(
            TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.completed:.0f}/{task.total:.0f} trials"),
            TextColumn("{task.fields[status]}"), TimeElapsedColumn(), console=self.console, refresh_per_second=2,
        )
        self.progress.start()
        self.task = self.progress.add_task(sweep, total=total, completed=done, status="")

    def update(self, done: int, pruned: int, failed: int, running: int, best: float | None) -> None:
        if self.progress is None:
            return
        best_text = "-" if best is None else f"{best:.1f}"
        self.progress.update(self.task, completed=done + pruned + failed,
                             status=f"complete {done}  pruned {pruned}  failed {failed}  running {running}  best {best_text}")

    def stop(self) -> None:
        if self.progress is not None:
            self.progress.stop()
            self.progress = None


def run_optuna(
    study: str, *, trials: int | None, preset: str | None, name: str | None, db: str | None, storage: Path,
    address: str | None, concurrency: int | None, device: str | None, dashboards: Path | None,
) -> int:
    """`snnsweep optuna <env>`: validate the spec (nothing written if bad), then run or continue the search."""
    spec = load_optuna_spec(study, preset).with_overrides(trials=trials, concurrency=concurrency)
    return _run(spec, name=name, db=db, storage=storage, address=address, device=device, dashboards=dashboards)


def resume_optuna(sweep: str, *, trials: int | None, db: str | None, storage: Path, address: str | None,
                  device: str | None, dashboards: Path | None) -> int:
    """`snnsweep resume <optuna sweep>`: continue the study from its stored spec and trial budget."""
    from snnsweep.optuna.study import spec_of_sweep  # optuna on first use: see study_frame

    engine = connect(db, create=False)
    try:
        spec = spec_of_sweep(engine, sweep).with_overrides(trials=trials)
    finally:
        engine.dispose()
    return _run(spec, name=sweep, db=db, storage=storage, address=address, device=device, dashboards=dashboards)


def _run(spec: Any, *, name: str | None, db: str | None, storage: Path, address: str | None, device: str | None,
         dashboards: Path | None) -> int:
    from snnsweep.optuna.search import SearchInterrupted, run_search  # Ray, optuna: only when a search runs

    label, address = preflight(name, default_sweep_name(spec), address, device)  # before the database is opened
    check_sweep_folders(storage, dashboards)
    sigterm_as_interrupt()
    url = resolve_url(db)
    engine = connect(db)
    err = Console(stderr=True, highlight=False)
    mode = "objectives " + " vs ".join(spec.objectives) + (", ASHA pruning" if spec.pruning.enabled else "")
    header = (f"search {label}: {spec.description or spec.name} (preset {spec.preset or '-'}; {spec.trials} trials "
              f"x {len(spec.seeds)} seeds; {mode})")
    try:
        outcome = run_search(engine, spec, storage, url, name=label, address=address,
                             reporter=SearchProgress(err, header), device=device)
    except SearchInterrupted as exc:
        return report_interrupted(err, f"interrupted: {exc.done}/{exc.total} trials finished and are in the study; "
                                  "unfinished ones were failed as interrupted and will be replaced.", label, db, storage,
                                  resume_options({"--dashboards": dashboards, "--address": address, "--device": device}))
    finally:
        engine.dispose()
    print_outcome(outcome, spec)
    out.print(f"results:     {url}  (snnsweep results {outcome.sweep})")
    out.print(f"study:       {outcome.study_name}  (optuna-dashboard {shlex.quote(url)})")
    if outcome.checkpoint_dir is not None:
        out.print(f"checkpoints: {outcome.checkpoint_dir}")
    show_dashboards(out, url, outcome.sweep, dashboards)
    return 0


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "-" if math.isnan(v) else f"{v:.4g}"
    return str(v)


def print_outcome(outcome: Any, spec: Any) -> None:
    now = f" ({outcome.trained_now} run now)" if outcome.trained_now is not None else ""
    out.print(f"search {outcome.sweep}: {outcome.completed} complete, {outcome.pruned} pruned, {outcome.failed} failed "
              f"of {outcome.total} trials{now}")
    if outcome.best is not None:
        b = outcome.best
        params = ", ".join(f"{k}={_fmt(v)}" for k, v in b["params"].items())
        out.print(f"best:        trial {b['number']}: mean return {b['value']:.1f} over {len(spec.seeds)} seeds ({params})")
        if outcome.worst_value is not None:
            pruned = "" if outcome.worst_pruned is None else (
                f"; pruned trials' last evaluations down to {outcome.worst_pruned:.1f}")
            out.print(f"worst:       mean return {outcome.worst_value:.1f} (completed trials){pruned}")
    if outcome.pareto:
        names = list(spec.objectives)
        table = Table(title="Pareto front", title_justify="left")
        table.add_column("trial", justify="right")
        for n in names:
            table.add_column(n, justify="right")
        table.add_column("parameters")
        for t in outcome.pareto:
            table.add_row(str(t["number"]), *(_fmt(v) for v in t["values"]),
                          ", ".join(f"{k}={_fmt(v)}" for k, v in t["params"].items()))
        out.print(table)


def study_frame(study: Any, spec: Any) -> list[dict[str, Any]]:
    """Finished trials as rows, best first (pruned trials by their last intermediate value)."""
    # optuna on first use: `resume` and `results` of a grid sweep ask is_optuna_sweep, and load neither Ray nor optuna
    from optuna.trial import TrialState

    sign = -1.0 if spec.directions[0] == "maximize" else 1.0
    rows = []
    for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.PRUNED, TrialState.FAIL)):
        value = t.values[0] if t.values else math.nan
        row = {"trial": t.number, "state": t.state.name.lower(), spec.objectives[0]: value}
        for extra, v in zip(spec.objectives[1:], (t.values or [])[1:]):
            row[extra] = v
        row.update({k: t.params.get(k, "-") for k in spec.params if spec.params[k].kind != "fixed"})
        row["snn trial ids"] = ",".join(str(i) for i in t.user_attrs.get("snn_trial_ids", []))
        rows.append(row)
    rows.sort(key=lambda r: (math.isnan(r[spec.objectives[0]]), sign * (r[spec.objectives[0]] if not math.isnan(r[spec.objectives[0]]) else 0)))
    return rows


def is_optuna_sweep(sweep: str, db: str | None) -> bool:
    """Whether `sweep` is a recorded Optuna search (False when there is no such sweep or database)."""
    try:
        engine = connect_readonly(db)
    except UserError:
        return False
    try:
        with engine.connect() as conn:
            return conn.execute(select(Sweep.kind).where(Sweep.name == sweep)).scalar() == "optuna"
    except Exception:  # no snn_ tables yet: not ours to explain; the caller's path reports it
        return False
    finally:
        engine.dispose()
