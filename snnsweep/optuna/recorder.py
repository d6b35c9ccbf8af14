"""The result recorder: a Tune callback in the driver that writes our snn_trials rows of a search.

A trial's rows (one per seed) are created when it starts, carrying the Optuna trial number in
`index` and `extra["optuna_trial"]`; the Optuna trial carries their ids in its user attribute
`snn_trial_ids`. A trial's final report fills them (through snnsweep.results.store) and then tells the
study; a trial stopped before its final report (pruned) or whose worker failed is told to the study
by the searcher first (tune_adapter.StudySearch) and its rows follow (`ended`). Both happen inside the
recorder's interrupt guard, so that the study and our rows never disagree about a trial. The
recorder also keeps the progress counts and the best value so far for the live progress line.
"""
from __future__ import annotations

import math
import pickle
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from ray import tune
from sqlalchemy import Engine

from snnsweep.agents.compiling import show_notice
from snnsweep.optuna.space import population_for, row_key
from snnsweep.optuna.spec import METRICS, OptunaSpec
from snnsweep.optuna.study import best_value, storage_trial_id
from snnsweep.optuna.trainable import NOTICES, PAYLOAD
from snnsweep.results import store
from snnsweep.results.store import TrialEnd
from snnsweep.sweep.core import trial_records, trial_row
from snnsweep.sweep.interrupts import InterruptGuard
from snnsweep.sweep.populations import Population

if TYPE_CHECKING:
    from snnsweep.optuna.tune_adapter import StudySearch

STOPPING = "stopping once Ray has stopped and the study is settled"  # what a press outside Tune's fit waits for


class SearchReporter(Protocol):
    """Live progress of a search; the CLI's is a rich progress line, tests pass None."""

    def start(self, sweep: str, total: int, done: int) -> None: ...
    def update(self, done: int, pruned: int, failed: int, running: int, best: float | None) -> None: ...
    def stop(self) -> None: ...


@dataclass
class _Live:
    number: int
    pop: Population
    tune_trial: Any = None  # Tune's Trial: where a failed worker's error is
    curve: list[list[float]] = field(default_factory=list)  # [env_steps, mean eval return]


class Recorder:
    """Our snn_trials rows of the search's trials (created when a trial starts, filled when it ends:
    completed, failed, pruned), progress counts and the best value so far."""

    def __init__(self, engine: Engine, spec: OptunaSpec, sweep_id: int, study: Any, checkpoint_dir: Path,
                 reporter: SearchReporter | None, counts: tuple[int, int, int]) -> None:
        self.engine, self.spec, self.sweep_id, self.study = engine, spec, sweep_id, study
        self.checkpoint_dir, self.reporter = checkpoint_dir, reporter
        self.completed, self.pruned, self.failed = counts
        self.live: dict[str, _Live] = {}
        self.interrupted = threading.Event()  # set on Ctrl-C / SIGTERM: later trial ends are not results
        self.guard = InterruptGuard(STOPPING, self.interrupted)
        self.searcher: StudySearch | None = None  # the searcher that tells the study (set by the driver)
        self.trained_now = 0
        self.best = best_value(study, spec)
        self.sign = 1.0 if spec.directions[0] == "maximize" else -1.0

    def callback(self) -> RecorderCallback:
        return RecorderCallback(self)

    def started(self, trial_id: str, config: dict[str, Any], tune_trial: Any = None) -> None:
        number = int(config["optuna_trial"])
        pop = population_for(self.spec, config, number, [])
        rows = [dict(
            **trial_row(self.spec.algorithm, pop.settings, p, index=number, key=row_key(number, p), population=pop.label),
            extra={"optuna_trial": number, "study": self.study.study_name},
        ) for p in pop.plans]
        pop.trial_ids = store.start_trials(self.engine, self.sweep_id, rows)
        self.study._storage.set_trial_user_attr(storage_trial_id(self.study, number), "snn_trial_ids", pop.trial_ids)
        self.live[trial_id] = _Live(number, pop, tune_trial)
        self._progress()

    def result(self, trial_id: str, result: dict[str, Any]) -> None:
        payload = result.pop(PAYLOAD, None)  # Tune allows callbacks to edit the result: keep it out of its state
        for message in filter(None, str(result.pop(NOTICES, "")).splitlines()):
            show_notice(message)  # once per driver, as a grid sweep's (snnsweep.sweep.driver)
        live = self.live.get(trial_id)
        if live is None or self.interrupted.is_set():
            return
        if not result.get("final"):
            live.curve.append([int(result.get("env_steps", 0)), float(result.get("eval_return", math.nan))])
            return
        with self.guard.section():  # our rows, then the study: both or (after Ctrl-C) neither
            if not self.interrupted.is_set():
                self._record_final(trial_id, live, result, payload)

    def _record_final(self, trial_id: str, live: _Live, result: dict[str, Any], payload: bytes | None) -> None:
        outcomes = pickle.loads(payload) if payload is not None else RuntimeError("the final report had no results")
        records = trial_records(live.pop, outcomes)
        for rec in records:
            rec.extra = {**rec.extra, "optuna_trial": live.number, "study": self.study.study_name,
                         "mean_eval_curve": live.curve}
        store.record_results(self.engine, self.sweep_id, records, self.checkpoint_dir)
        self.searcher.tell(trial_id, result, False)  # from now on the searcher tells no other end of it
        self.trained_now += 1
        if result.get("failed"):
            self.failed += 1
        else:
            self.completed += 1
            value = result.get(METRICS[self.spec.objectives[0]])
            if value is not None and math.isfinite(value) and (self.best is None or self.sign * (value - self.best) > 0):
                self.best = float(value)
        self._progress()

    def forget(self, trial_id: str) -> None:
        self.live.pop(trial_id, None)
        self._progress()

    def ended(self, trial_id: str, failed: bool) -> None:
        """A trial stopped before its final report (pruned) or its worker failed: the searcher has just told
        the study so, inside the guard; our rows follow."""
        live = self.live.pop(trial_id, None)
        if live is None:
            self._progress()
            return
        error = _error_text(live.tune_trial) if failed else None
        status = "failed" if error else "pruned"
        steps = live.curve[-1][0] if live.curve else 0
        store.end_trials(self.engine, live.pop.trial_ids, TrialEnd(
            status, error, steps, {"optuna_trial": live.number, "study": self.study.study_name, "mean_eval_curve": live.curve},
        ))
        self.trained_now += 1
        if error:
            self.failed += 1
        else:
            self.pruned += 1
        self._progress()

    def _progress(self) -> None:
        if self.reporter is not None:
            self.reporter.update(self.completed, self.pruned, self.failed, len(self.live), self.best)


class RecorderCallback(tune.Callback):
    """What Tune tells the driver about a trial, handed to the recorder."""

    def __init__(self, recorder: Recorder) -> None:
        self.recorder = recorder

    def on_trial_start(self, iteration, trials, trial, **info):  # noqa: ANN001
        self.recorder.started(trial.trial_id, trial.config, trial)

    def on_trial_result(self, iteration, trials, trial, result, **info):  # noqa: ANN001
        self.recorder.result(trial.trial_id, result)

    # the searcher already recorded the end, with the study (StudySearch.on_trial_complete)
    def on_trial_complete(self, iteration, trials, trial, **info):  # noqa: ANN001
        self.recorder.forget(trial.trial_id)

    def on_trial_error(self, iteration, trials, trial, **info):  # noqa: ANN001
        self.recorder.forget(trial.trial_id)

    def __getstate__(self) -> dict:  # Tune pickles its callbacks (never restored here)
        return {}


def _error_text(trial: Any) -> str:
    path = getattr(trial, "error_file", None) if trial is not None else None
    try:
        lines = [ln for ln in Path(path).read_text().splitlines() if ln.strip()] if path else []
    except OSError:
        lines = []
    return f"trial failed: {lines[-1] if lines else 'worker error'}"
