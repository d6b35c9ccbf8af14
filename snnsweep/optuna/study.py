"""The Optuna study of a search, in the results database, and how our rows follow it.

The study lives in the results database itself (Optuna's RDB storage on the same URL; study name =
sweep name), so `optuna-dashboard <db url>` shows it. It is the record of how each trial ended: a
driver that stopped or died leaves trials RUNNING, which the next run fails as INTERRUPTED (not
counted, replaced), and our rows are brought in line with it (`reconcile_rows`). Reading a search
(`snnsweep results`) needs only this module: neither Ray nor torch.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import optuna
from optuna.trial import TrialState
from sqlalchemy import Engine

from snnsweep.errors import UserError
from snnsweep.optuna.spec import OptunaSpec, parse_optuna_spec
from snnsweep.results import store
from snnsweep.results.store import TrialEnd
from snnsweep.spec import check_sweep_name
from snnsweep.sweep.core import default_sweep_name

KIND = "optuna"  # the sweep kind of a search in our sweeps table
INTERRUPTED = "interrupted"  # user attribute of an Optuna trial that a stopped driver left unfinished


@dataclass
class SearchOutcome:
    sweep: str
    sweep_id: int
    study_name: str
    storage_url: str
    total: int  # the trial budget
    completed: int
    pruned: int
    failed: int
    trained_now: int | None  # trials run by this command (None: a read of the study)
    best: dict[str, Any] | None  # single objective: number, value, params
    pareto: list[dict[str, Any]] = field(default_factory=list)  # multi-objective: the front
    worst_value: float | None = None  # the worst completed trial
    worst_pruned: float | None = None  # the worst last evaluation of a pruned trial (fewer steps: not comparable)
    checkpoint_dir: Path | None = None


def prepare(engine: Engine, spec: OptunaSpec, name: str | None = None) -> tuple[int, str]:
    """Record the search in our sweeps table (or verify the one recorded has the same spec), with its trial
    budget; (sweep id, sweep name)."""
    name = check_sweep_name(name or default_sweep_name(spec))
    sweep_id = store.create_or_verify_sweep(
        engine, name=name, kind=KIND, algorithm=spec.algorithm, preset=spec.preset, spec_path=spec.path,
        spec_toml=spec.source, spec_json=spec.resolved, spec_hash=spec.spec_hash, trials=[],
    )
    store.set_trial_budget(engine, sweep_id, spec.trials)
    return sweep_id, name


def storage_for(url: str) -> optuna.storages.RDBStorage:
    """Optuna's RDB storage on our database URL; it creates and migrates only Optuna's own tables."""
    kwargs: dict[str, Any] = {}
    if url.startswith("sqlite"):
        kwargs = {"connect_args": {"timeout": 30}}  # wait for our writer instead of "database is locked"
    return optuna.storages.RDBStorage(url, engine_kwargs=kwargs)


def open_study(spec: OptunaSpec, storage: Any, name: str) -> optuna.Study:
    """Load the sweep's study or create it; refuse one whose objectives differ from the spec's."""
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(storage=storage, study_name=name, directions=spec.directions, load_if_exists=True)
    have = [d.name.lower() for d in study.directions]
    if have != spec.directions:
        raise UserError(f"study {name!r} in the database optimises {have}, the spec asks for {spec.directions}; "
                        "use another --name")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        study.set_metric_names(spec.metrics)  # names on optuna-dashboard's axes
    return study


def load_study(url: str, name: str) -> optuna.Study:
    """The study of an optuna sweep, read with the Optuna API (what optuna-dashboard shows)."""
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    try:
        return optuna.load_study(study_name=name, storage=storage_for(url))
    except KeyError:
        raise UserError(f"the database has no Optuna study named {name!r}") from None


def storage_trial_id(study: optuna.Study, number: int) -> int:
    """The storage's id of the study's trial `number` (what the storage's writes take)."""
    return study._storage.get_trial_id_from_study_id_trial_number(study._study_id, number)


def fail_unfinished(study: optuna.Study) -> list[int]:
    """Trials a stopped or killed driver left RUNNING/WAITING become FAIL (marked interrupted); their numbers."""
    numbers = []
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING, TrialState.WAITING)):
        study._storage.set_trial_user_attr(t._trial_id, INTERRUPTED, True)
        study._storage.set_trial_state_values(t._trial_id, TrialState.FAIL)
        numbers.append(t.number)
    return numbers


def finished_count(study: optuna.Study) -> tuple[int, int, int]:
    """(completed, pruned, failed) trials; interrupted trials are not counted (they did not finish)."""
    c = p = f = 0
    for t in study.get_trials(deepcopy=False):
        if t.state == TrialState.COMPLETE:
            c += 1
        elif t.state == TrialState.PRUNED:
            p += 1
        elif t.state == TrialState.FAIL and not t.user_attrs.get(INTERRUPTED):
            f += 1
    return c, p, f


def best_value(study: optuna.Study, spec: OptunaSpec) -> float | None:
    """The best value so far of a single-objective study (None: several objectives, or nothing completed)."""
    if spec.multi_objective:
        return None
    try:
        return float(study.best_value)
    except ValueError:  # no completed trial yet
        return None


def reconcile_rows(engine: Engine, sweep_id: int, study: optuna.Study, interrupted: list[int]) -> None:
    """Bring our rows in line with the study, the record of how each trial ended: rows of the trials
    failed as `interrupted` become failed, saying so; rows still pending/running of trials that the study
    has as pruned or failed (a driver killed between the two writes) take that end."""
    ends = {t.number: _end_of(t, study.study_name)
            for t in study.get_trials(deepcopy=False, states=(TrialState.PRUNED, TrialState.FAIL))
            if not t.user_attrs.get(INTERRUPTED)}
    store.settle_open_trials(engine, sweep_id, failed=interrupted, ends=ends, error=(
        "interrupted: the driver stopped before the trial finished (not counted; a new trial takes its place)"))


def _end_of(t: optuna.trial.FrozenTrial, study_name: str) -> TrialEnd:
    """What our rows of a pruned or failed Optuna trial say: its end, its curve of mean evaluation returns."""
    curve = [[int(k), float(v)] for k, v in sorted(t.intermediate_values.items())]
    pruned = t.state == TrialState.PRUNED
    return TrialEnd(
        status="pruned" if pruned else "failed",
        error=None if pruned else str(t.user_attrs.get("error") or "trial failed (its error was not recorded)"),
        env_steps=curve[-1][0] if curve else 0,
        extra={"optuna_trial": t.number, "study": study_name, "mean_eval_curve": curve},
        finished_at=t.datetime_complete,
    )


def summarize_study(study: optuna.Study, spec: OptunaSpec, name: str, url: str, sweep_id: int,
                    trained_now: int | None, checkpoint_dir: Path | None = None) -> SearchOutcome:
    completed, pruned, failed = finished_count(study)
    done = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    outcome = SearchOutcome(name, sweep_id, name, url, spec.trials, completed, pruned, failed, trained_now,
                            best=None, checkpoint_dir=checkpoint_dir)
    if not done:
        return outcome
    if spec.multi_objective:
        outcome.pareto = [{"number": t.number, "values": list(t.values), "params": dict(t.params)}
                          for t in sorted(study.best_trials, key=lambda t: t.number)]
    else:
        best = study.best_trial
        outcome.best = {"number": best.number, "value": best.value, "params": dict(best.params)}
        worst = min if spec.directions[0] == "maximize" else max
        outcome.worst_value = worst(t.value for t in done)
        pruned = [t.value for t in study.get_trials(deepcopy=False, states=(TrialState.PRUNED,)) if t.value is not None]
        outcome.worst_pruned = worst(pruned) if pruned else None
    return outcome


def spec_of_sweep(engine: Engine, name: str) -> OptunaSpec:
    """The spec an optuna sweep was created from (stored TOML and preset), hash-checked."""
    sweep = store.sweep_by_name(engine, name)
    if sweep.kind != KIND:
        raise UserError(f"sweep {name!r} is a {sweep.kind} sweep, not an Optuna search")
    spec = parse_optuna_spec(sweep.spec_toml, sweep.spec_path or f"{name}.toml", sweep.preset or None)
    if spec.spec_hash != sweep.spec_hash:
        raise UserError(f"sweep {name!r}: its stored spec no longer validates to the same hash; "
                        "start it again under a new --name")
    return spec.with_overrides(trials=sweep.n_trials) if sweep.n_trials else spec
