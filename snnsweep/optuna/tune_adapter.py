"""Where the search leans on Ray Tune's private internals: its searcher and its ASHA rungs.

Ray's OptunaSearch tells a stopped trial COMPLETE with its last intermediate value; ours tells it
PRUNED, fails a trial whose member failed, keys intermediate values by environment steps and puts the
Optuna trial number into the config. Doing so drives OptunaSearch's private `_ot_trials` (Tune
trial id -> Optuna trial), `_ot_study` and `_completed_trials`. On resume, ASHA is given the study's
earlier rung results through its private `_brackets[0]._rungs`. Nothing else in snnsweep touches
Ray's private attributes; tests/optuna/test_optuna_tune_adapter.py checks, against the installed Ray, that
they exist and behave as used here.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import optuna
from optuna.trial import TrialState
from ray.tune.search.optuna import OptunaSearch

from snnsweep.optuna.space import define_space, make_sampler
from snnsweep.optuna.spec import OptunaSpec
from snnsweep.sweep.interrupts import InterruptGuard


class StudySearch(OptunaSearch):
    """Ray's OptunaSearch over a study already in `storage`, with our reading of a trial's end: a stop
    before the final report is PRUNED; a failed member fails the trial. Every end told to the study is
    then passed to `on_end(trial_id, error)`, inside `guard.section()`, so that the study and our rows
    change together; after an interrupt (`guard.flag`) a trial's end is not its result: it stays
    RUNNING and the next run fails it as interrupted."""

    def __init__(self, spec: OptunaSpec, storage: Any, name: str, n_existing: int, guard: InterruptGuard,
                 on_end: Callable[[str, bool], None]) -> None:
        modes = ["max" if d == "maximize" else "min" for d in spec.directions]
        multi = spec.multi_objective
        super().__init__(  # create_study(load_if_exists=True) inside
            define_space(spec), metric=spec.metrics if multi else spec.metrics[0], mode=modes if multi else modes[0],
            sampler=make_sampler(spec, n_existing), study_name=name, storage=storage,
        )
        self.objective_metrics, self.guard, self.on_end = spec.metrics, guard, on_end

    def suggest(self, trial_id: str) -> dict | None:
        config = super().suggest(trial_id)
        if isinstance(config, dict):
            config["optuna_trial"] = self._ot_trials[trial_id].number
        return config

    def on_trial_result(self, trial_id: str, result: dict) -> None:
        if self.multi or trial_id in self._completed_trials or result.get("final"):
            return
        value = result.get(self.objective_metrics[0])
        if value is not None and math.isfinite(value):
            self._ot_trials[trial_id].report(float(value), int(result.get("env_steps", 0)))

    def on_trial_complete(self, trial_id: str, result: dict | None = None, error: bool = False) -> None:
        with self.guard.section():  # the study and our rows change together: a Ctrl-C cannot split them
            if not self.guard.flag.is_set() and self.tell(trial_id, result, error):
                self.on_end(trial_id, error)

    def tell(self, trial_id: str, result: dict | None, error: bool) -> bool:
        """Tell the study how a trial ended (once); False when it is not ours to tell."""
        if trial_id in self._completed_trials or trial_id not in self._ot_trials:
            return False
        ot_trial = self._ot_trials[trial_id]
        values = None
        if error or not result:
            state = TrialState.FAIL
        elif result.get("final") and result.get("failed"):
            state = TrialState.FAIL
            ot_trial.set_user_attr("error", str(result["failed"])[:2000])
        elif result.get("final"):
            state, values = TrialState.COMPLETE, [float(result[m]) for m in self.objective_metrics]
        else:
            self.on_trial_result(trial_id, result)  # the stopping result is the last intermediate value
            state = TrialState.PRUNED
        self._ot_study.tell(ot_trial, values if values is None or self.multi else values[0], state=state)
        self._completed_trials.add(trial_id)
        return True

    @property
    def multi(self) -> bool:
        return len(self.objective_metrics) > 1

    def __getstate__(self) -> dict:  # Tune pickles its searcher (never restored here): leave the driver's parts out
        return {k: v for k, v in self.__dict__.items() if k not in ("guard", "on_end")}

    def save_to_dir(self, checkpoint_dir: str, session_str: str = "default") -> None:
        pass  # the study in the database is the searcher's state; Tune's copy is never restored (Ray issue 30861)


def seed_asha_rungs(scheduler: Any, study: optuna.Study) -> int:
    """On resume, give ASHA the rung results of the study's finished trials, as an uninterrupted search
    would have recorded them, so the first trials after a resume are pruned against the earlier ones.

    Tune's scheduler state, like its searcher's, is never restored (Ray issue 30861): the Optuna storage
    is the record. A rung at milestone m holds a trial's m-th report, i.e. its m-th intermediate value
    (intermediate values are keyed by environment steps, one per periodic evaluation). Returns the
    number of entries seeded.
    """
    brackets = getattr(scheduler, "_brackets", None)
    if not brackets:
        return 0
    seeded = 0
    for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.PRUNED)):
        values = [v for _, v in sorted(t.intermediate_values.items())]
        for milestone, recorded in brackets[0]._rungs:
            i = int(math.ceil(milestone))
            if 1 <= i <= len(values) and math.isfinite(values[i - 1]):
                recorded[f"optuna-{t.number}"] = float(values[i - 1])
                seeded += 1
    return seeded
