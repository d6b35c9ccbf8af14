"""The Optuna study in the results database: separate tables, interrupted trials, Pareto fronts (no Ray)."""
from __future__ import annotations

from optuna.distributions import FloatDistribution
from optuna.storages._rdb import models as optuna_models
from optuna.trial import create_trial
from sqlalchemy import inspect, text

from snnsweep.optuna.spec import load_optuna_spec
from snnsweep.optuna.study import open_study, storage_for, summarize_study
from snnsweep.results import connect
from snnsweep.results.schema import SNN_TABLES
from support.optuna_cases import interrupted_trials_case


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
