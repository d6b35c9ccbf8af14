"""Ray Tune's private attributes that snnsweep.optuna.tune_adapter drives, checked against the installed Ray.

OptunaSearch's `_ot_trials`, `_ot_study` and `_completed_trials` and ASHA's `_brackets[0]._rungs` are
not Ray's API: a Ray release may rename them or change what they hold. These tests fail when that
happens, before a search would (no Ray instance is started: searchers and schedulers work without one).
"""
from __future__ import annotations

import math
import threading
from pathlib import Path

import optuna
import pytest
from optuna.distributions import FloatDistribution
from optuna.trial import TrialState, create_trial
from ray import cloudpickle
from ray.tune.schedulers import ASHAScheduler
from ray.tune.schedulers.trial_scheduler import TrialScheduler
from ray.tune.search.optuna import OptunaSearch

from snnsweep.optuna.space import define_space
from snnsweep.optuna.spec import OptunaSpec, load_optuna_spec
from snnsweep.optuna.study import open_study, storage_for
from snnsweep.optuna.tune_adapter import StudySearch, seed_asha_rungs
from snnsweep.sweep.interrupts import InterruptGuard


def _spec(objectives: tuple[str, ...] = ("return",)) -> OptunaSpec:
    spec = load_optuna_spec("pendulum", "smoke")
    return type(spec)(**{**spec.__dict__, "objectives": objectives})


def _searcher(tmp_path: Path, spec: OptunaSpec) -> tuple[StudySearch, optuna.Study, list]:
    storage = storage_for(f"sqlite:///{tmp_path / 'r.db'}")
    study = open_study(spec, storage, "s")
    ends: list[tuple[str, bool]] = []
    searcher = StudySearch(spec, storage, "s", 0, InterruptGuard("stopping", threading.Event()),
                           lambda trial_id, error: ends.append((trial_id, error)))
    return searcher, study, ends


def test_ray_optuna_search_keeps_its_trials_study_and_told_trials_where_the_adapter_reads_them(tmp_path: Path) -> None:
    spec = _spec()
    storage = storage_for(f"sqlite:///{tmp_path / 'r.db'}")
    open_study(spec, storage, "s")
    plain = OptunaSearch(define_space(spec), metric="eval_return", mode="max", study_name="s", storage=storage)
    assert isinstance(plain._ot_study, optuna.Study) and plain._ot_study.study_name == "s"
    assert plain._ot_trials == {} and plain._completed_trials == set()
    config = plain.suggest("t0")
    trial = plain._ot_trials["t0"]  # suggest asks the study and keeps the trial under Tune's trial id
    assert isinstance(trial, optuna.trial.Trial) and trial.number == 0 and set(config) >= {"alpha", "threshold"}
    plain.on_trial_complete("t0", {"eval_return": -5.0})
    assert "t0" in plain._completed_trials  # what a told trial is marked with, and what Ray's own checks read
    assert plain._ot_study.trials[0].state == TrialState.COMPLETE


def test_a_stop_before_the_final_report_is_pruned_at_its_env_steps(tmp_path: Path) -> None:
    searcher, study, ends = _searcher(tmp_path, _spec())
    config = searcher.suggest("t0")
    assert config["optuna_trial"] == 0 and study.trials[0].state == TrialState.RUNNING
    assert {k: config[k] for k in study.trials[0].params} == study.trials[0].params
    searcher.on_trial_result("t0", {"eval_return": -900.0, "env_steps": 100, "final": False})
    searcher.on_trial_complete("t0", {"eval_return": -800.0, "env_steps": 200, "final": False})
    searcher.on_trial_complete("t0", {"eval_return": -700.0, "env_steps": 300, "final": False})  # told once only
    t = study.trials[0]
    assert t.state == TrialState.PRUNED and t.intermediate_values == {100: -900.0, 200: -800.0}
    assert ends == [("t0", False)] and "t0" in searcher._completed_trials


def test_final_reports_complete_or_fail_the_trial(tmp_path: Path) -> None:
    searcher, study, ends = _searcher(tmp_path, _spec())
    searcher.suggest("ok")
    searcher.suggest("bad")
    searcher.suggest("crashed")
    assert searcher.tell("ok", {"final": True, "failed": "", "eval_return": -150.0}, False)
    assert not searcher.tell("ok", {"final": True, "failed": "", "eval_return": 0.0}, False)  # not twice
    searcher.on_trial_complete("bad", {"final": True, "failed": "member 1: diverged", "eval_return": math.nan})
    searcher.on_trial_complete("crashed", None, error=True)
    ok, bad, crashed = study.trials
    assert (ok.state, ok.value) == (TrialState.COMPLETE, -150.0)
    assert bad.state == TrialState.FAIL and bad.user_attrs["error"] == "member 1: diverged"
    assert crashed.state == TrialState.FAIL
    assert ends == [("bad", False), ("crashed", True)]  # the recorder writes the final report's end itself


def test_several_objectives_are_told_as_values_and_nothing_is_reported_on_the_way(tmp_path: Path) -> None:
    searcher, study, _ = _searcher(tmp_path, _spec(("return", "spikes")))
    searcher.suggest("t0")
    searcher.on_trial_result("t0", {"eval_return": -900.0, "env_steps": 100, "final": False})
    searcher.tell("t0", {"final": True, "failed": "", "eval_return": -150.0, "spikes_per_inference": 40.0}, False)
    assert study.trials[0].values == [-150.0, 40.0] and study.trials[0].intermediate_values == {}


def test_after_an_interrupt_a_trials_end_is_not_its_result(tmp_path: Path) -> None:
    searcher, study, ends = _searcher(tmp_path, _spec())
    searcher.suggest("t0")
    searcher.guard.flag.set()
    searcher.on_trial_complete("t0", {"eval_return": -800.0, "env_steps": 200, "final": False})
    assert study.trials[0].state == TrialState.RUNNING and ends == [] and "t0" not in searcher._completed_trials


def test_tune_can_pickle_the_searcher_without_the_drivers_parts(tmp_path: Path) -> None:
    """Tune pickles its searcher with cloudpickle (a copy never restored here)."""
    searcher, _, _ = _searcher(tmp_path, _spec())
    state = searcher.__getstate__()
    assert "guard" not in state and "on_end" not in state and "_ot_trials" in state
    assert cloudpickle.loads(cloudpickle.dumps(searcher)).objective_metrics == ["eval_return"]


def test_resume_seeds_asha_rungs_from_the_studys_finished_trials() -> None:
    study = optuna.create_study(direction="maximize")
    dist = {"alpha": FloatDistribution(0.0, 1.0)}
    # intermediate values keyed by env steps, deliberately added out of order
    study.add_trial(create_trial(state=TrialState.COMPLETE, value=-100.0, params={"alpha": 0.1}, distributions=dist,
                                 intermediate_values={300: -150.0, 100: -900.0, 200: -400.0}))
    study.add_trial(create_trial(state=TrialState.PRUNED, params={"alpha": 0.2}, distributions=dist,
                                 intermediate_values={100: -1200.0}))
    study.add_trial(create_trial(state=TrialState.FAIL, params={"alpha": 0.3}, distributions=dist,
                                 intermediate_values={100: 5.0}))  # failed trials never count
    scheduler = ASHAScheduler(time_attr="training_iteration", metric="eval_return", mode="max", max_t=4,
                              grace_period=1, reduction_factor=3)
    assert seed_asha_rungs(scheduler, study) == 3
    rungs = {milestone: recorded for milestone, recorded in scheduler._brackets[0]._rungs}
    assert rungs == {3: {"optuna-0": -150.0}, 1: {"optuna-0": -900.0, "optuna-1": -1200.0}}

    class NewTrial:  # what the bracket reads of a Tune trial
        trial_id = "resumed_00000"

    bracket = scheduler._brackets[0]
    # the first trial after a resume is judged against the earlier ones at the first rung
    assert bracket.on_result(NewTrial(), 1, -1300.0) == TrialScheduler.STOP
    NewTrial.trial_id = "resumed_00001"
    assert bracket.on_result(NewTrial(), 1, -800.0) == TrialScheduler.CONTINUE


@pytest.mark.parametrize("attribute", ["_ot_trials", "_ot_study", "_completed_trials"])
def test_the_adapter_fails_loudly_without_rays_attribute(tmp_path: Path, attribute: str) -> None:
    """Were Ray to rename one, the adapter raises instead of telling the study nothing."""
    searcher, _, _ = _searcher(tmp_path, _spec())
    searcher.suggest("t0")
    delattr(searcher, attribute)
    with pytest.raises(AttributeError, match=attribute):
        searcher.tell("t0", {"final": True, "failed": "", "eval_return": -1.0}, False)
