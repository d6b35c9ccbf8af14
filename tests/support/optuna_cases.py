"""Test helper: one Optuna storage case that the tests run on SQLite and again on PostgreSQL."""
from __future__ import annotations

from optuna.distributions import FloatDistribution
from optuna.trial import TrialState, create_trial
from sqlalchemy import select
from sqlalchemy.orm import Session

from snnsweep.optuna.space import trial_plans
from snnsweep.optuna.spec import load_optuna_spec
from snnsweep.optuna.study import (
    INTERRUPTED,
    fail_unfinished,
    finished_count,
    open_study,
    prepare,
    reconcile_rows,
    storage_for,
)
from snnsweep.results import connect
from snnsweep.results.schema import Sweep, Trial


def interrupted_trials_case(url: str) -> None:
    """The study and our rows after a stopped and a killed driver, on the database at `url` (SQLite or PostgreSQL)."""
    engine = connect(url)
    spec = load_optuna_spec("pendulum", "smoke")
    sweep_id, name = prepare(engine, spec)
    with Session(engine) as s:
        sweep = s.get_one(Sweep, sweep_id)
        assert (sweep.kind, sweep.n_trials, name) == ("optuna", spec.trials, "optuna-pendulum-smoke")
    study = open_study(spec, storage_for(url), name)
    dist = {"alpha": FloatDistribution(0, 1)}
    study.add_trial(create_trial(params={"alpha": 0.1}, distributions=dist, value=-100.0))
    study.add_trial(create_trial(params={"alpha": 0.2}, distributions=dist, value=-900.0, state=TrialState.PRUNED,
                                 intermediate_values={100: -1000.0, 200: -900.0}))
    pruned = study.trials[-1]  # a driver was killed after telling the study, before updating our rows
    running = study.ask(dist)  # a driver died while this one trained
    with Session(engine) as s, s.begin():
        for number in (pruned.number, running.number):
            for p in trial_plans(spec, {"alpha": 0.3, "beta": 0.3, "threshold": 1.0}, number):
                s.add(Trial(sweep_id=sweep_id, index=p.index, key=f"k{number}-{p.seed}", population="x",
                            algorithm="td3", env_id="Pendulum-v1", variant=p.variant, network="snn", seed=p.seed,
                            budget=1, budget_unit="steps", settings={}, status="running"))

    numbers = fail_unfinished(study)
    reconcile_rows(engine, sweep_id, study, numbers)

    assert numbers == [running.number]
    t = study.trials[running.number]
    assert t.state == TrialState.FAIL and t.user_attrs[INTERRUPTED] is True
    assert finished_count(study) == (1, 1, 0)  # the interrupted one is neither finished nor failed
    assert fail_unfinished(study) == []  # idempotent
    with Session(engine) as s:
        rows = s.scalars(select(Trial).where(Trial.index == running.number)).all()
        ended = s.scalars(select(Trial).where(Trial.index == pruned.number)).all()
    assert rows and all(r.status == "failed" and r.error.startswith("interrupted") for r in rows)
    assert ended and all(r.status == "pruned" and r.env_steps == 200 and r.error is None for r in ended)
    assert all(r.extra["mean_eval_curve"] == [[100, -1000.0], [200, -900.0]] for r in ended)
    engine.dispose()
