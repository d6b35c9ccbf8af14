"""The Optuna study in the results database: separate tables, interrupted trials, Pareto fronts (no Ray)."""
from __future__ import annotations

from optuna.distributions import FloatDistribution
from optuna.storages._rdb import models as optuna_models
from optuna.trial import TrialState, create_trial
from sqlalchemy import inspect, select, text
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
    summarize_study,
)
from snnsweep.results import connect
from snnsweep.results.schema import SNN_TABLES, Sweep, Trial


def _schema(engine) -> dict[str, str]:  # noqa: ANN001
    with engine.connect() as conn:
        return dict(conn.execute(text("SELECT name, sql FROM sqlite_master WHERE type IN ('table', 'index') AND sql IS NOT NULL")).all())


def test_optuna_and_our_schema_never_touch_each_other(tmp_path) -> None:  # noqa: ANN001
    url = f"sqlite:///{tmp_path / 'r.db'}"
    optuna_tables = set(optuna_models.BaseModel.metadata.tables)
    ours = {t.name for t in SNN_TABLES}
    assert ours and all(n.startswith("snn_") for n in ours)
    assert not any(n.startswith("snn_") for n in optuna_tables) and not optuna_tables & ours

    storage_for(url)  # Optuna first: it creates (and stamps) only its own tables
    engine = connect(url)
    after_ours = _schema(engine)
    assert set(inspect(engine).get_table_names()) == ours | optuna_tables | {"alembic_version"}
    storage_for(url)  # Optuna again, on a file that has our tables: nothing of ours changes
    connect(url)
    assert _schema(engine) == after_ours


def test_interrupted_trials_fail_and_do_not_count(tmp_path) -> None:  # noqa: ANN001
    interrupted_trials_case(f"sqlite:///{tmp_path / 'r.db'}")


def interrupted_trials_case(url: str) -> None:
    """The study and our rows after a stopped and a killed driver (test_postgres runs it on PostgreSQL)."""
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


def test_pareto_front_of_a_multi_objective_study(tmp_path) -> None:  # noqa: ANN001
    url = f"sqlite:///{tmp_path / 'r.db'}"
    spec = load_optuna_spec("pendulum", "smoke")
    spec = type(spec)(**{**spec.__dict__, "objectives": ("return", "spikes")})
    study = open_study(spec, storage_for(url), "mo")
    dist = {"alpha": FloatDistribution(0, 1)}
    points = [(-200.0, 50.0), (-150.0, 80.0), (-300.0, 60.0), (-250.0, 10.0), (-150.0, 90.0)]
    for i, values in enumerate(points):
        study.add_trial(create_trial(params={"alpha": i / 10}, distributions=dist, values=list(values)))
    outcome = summarize_study(study, spec, "mo", url, 0, None)
    # maximise return, minimise spikes: (-300, 60) is dominated by (-200, 50); (-150, 90) by (-150, 80)
    assert sorted(tuple(p["values"]) for p in outcome.pareto) == [(-250.0, 10.0), (-200.0, 50.0), (-150.0, 80.0)]
    assert outcome.best is None and outcome.completed == 5
