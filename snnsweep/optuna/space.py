"""The search space of an Optuna search, its sampler, and what a point of the space trains.

A point (alpha, beta, threshold, T, sigma, encoding, timing) is ONE trial, trained for all the spec's
seeds as one population (`population_for`); our rows of it are keyed by `row_key`. The sampler is
TPE, seeded by `sampler_seed + len(study.trials)` so a resumed search does not replay the first
run's random draws, with the constant liar for concurrent trials (multi-objective TPE when the spec
has several objectives).
"""
from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import optuna

from snnsweep.optuna.spec import OptunaSpec, Param
from snnsweep.sweep.grid import TrialPlan
from snnsweep.sweep.populations import Population, settings_for


def suggest(trial: Any, p: Param) -> Any:
    """Ask Optuna for one parameter (a fixed one is not asked: it is a constant of the study)."""
    if p.kind == "float":
        return trial.suggest_float(p.name, p.low, p.high, log=p.log)
    if p.kind == "int":
        return trial.suggest_int(p.name, int(p.low), int(p.high), log=p.log)
    if p.kind == "choice":
        return trial.suggest_categorical(p.name, list(p.choices))
    raise ValueError(p.kind)


def define_space(spec: OptunaSpec) -> Callable[[Any], dict[str, Any]]:
    """Optuna define-by-run space: samples the free parameters and returns the fixed and tied ones."""
    params = list(spec.params.values())

    def space(trial: Any) -> dict[str, Any]:
        sampled = {p.name: suggest(trial, p) for p in params if p.kind != "fixed"}
        return constants(spec, sampled)

    return space


def constants(spec: OptunaSpec, sampled: dict[str, Any]) -> dict[str, Any]:
    """What a trial does not sample: fixed parameters, and beta when it is tied to alpha."""
    out = {p.name: p.value for p in spec.params.values() if p.kind == "fixed"}
    if spec.beta_tied:
        out["beta"] = sampled.get("alpha", out.get("alpha"))
    return out


def any_params(spec: OptunaSpec) -> dict[str, Any]:
    """Some point of the space (its lower ends): the settings that do not depend on the point come from it."""
    point = {}
    for p in spec.params.values():
        point[p.name] = p.value if p.kind == "fixed" else p.choices[0] if p.kind == "choice" else p.low
    if spec.beta_tied:
        point["beta"] = point["alpha"]
    return point


def make_sampler(spec: OptunaSpec, n_existing: int) -> optuna.samplers.TPESampler:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        return optuna.samplers.TPESampler(
            seed=spec.sampler_seed + n_existing, n_startup_trials=spec.startup_trials, multivariate=True,
            constant_liar=True,  # concurrent trials: pretend running ones scored badly, so they differ
        )


def trial_plans(spec: OptunaSpec, params: dict[str, Any], number: int) -> list[TrialPlan]:
    """One plan per seed of an Optuna trial; `index` is the Optuna trial number."""
    settings = settings_for(spec, TrialPlan(0, "snn", "snn", 0))  # the [agent] defaults for unset shape fields
    sigma = float(params.get("sigma", 0.0))
    return [
        TrialPlan(
            index=number, variant="snn-random" if sigma > 0 else "snn-uniform", network="snn", seed=int(seed),
            alpha=float(params["alpha"]), beta=float(params["beta"]), threshold=float(params["threshold"]),
            sigma=sigma, sim_time=int(params.get("sim_time", settings.sim_time)),
            encoding=str(params.get("encoding", settings.encoding)), timing=str(params.get("timing", settings.timing)),
        )
        for seed in spec.seeds
    ]


def population_for(spec: OptunaSpec, params: dict[str, Any], number: int, trial_ids: list[int]) -> Population:
    plans = trial_plans(spec, params, number)
    return Population(
        label=f"optuna-{number}", algorithm=spec.algorithm, settings=settings_for(spec, plans[0]), plans=plans,
        trial_ids=trial_ids, emulator_episodes=spec.execution.emulator_episodes,
    )


def row_key(number: int, plan: TrialPlan) -> str:
    return f"optuna={number},{plan.key}"


def n_reports(settings: Any) -> int:
    """Reports of one trial: one per periodic evaluation (at k * eval_every < steps), then the final one."""
    periodic = (settings.steps - 1) // settings.eval_every if settings.eval_every else 0
    return periodic + 1
