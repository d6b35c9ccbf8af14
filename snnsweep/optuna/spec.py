"""Optuna search specs (`sweeps/optuna-<env>.toml`): loading, presets and validation into `OptunaSpec`.

A search spec is the sibling of a grid spec (snnsweep.spec): the same [sweep], [agent],
[execution] and [presets] sections, the same validation helpers and error style, but a
[search] space that Optuna samples instead of a [grid] that is expanded:

    [search]   per parameter: {low, high[, log]} a range (integers for sim_time), a list of
               choices, or a single value (fixed). beta = "alpha" ties beta to alpha.
               Parameters: alpha, beta, threshold, sim_time, sigma (0 = uniform), encoding, timing.
    [optuna]   trials, seeds (each trial trains all of them as one population and is scored by
               their mean), sampler_seed, startup_trials, objectives, concurrency
    [pruning]  ASHA on the intermediate deterministic evaluation return: enabled, grace_evals,
               reduction_factor

The sweep identity (spec_hash) leaves out `optuna.trials` and `optuna.concurrency`: asking for more
trials, or running on a bigger cluster, continues the same study instead of starting another.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from snnsweep import params
from snnsweep.errors import UserError, did_you_mean, echo
from snnsweep.spec import (
    DEFAULT_EMULATOR_EPISODES,
    Execution,
    SpecCommon,
    apply_preset,
    check_agent,
    check_keys,
    check_sweep_name,
    expect_table,
    find_spec,
    finite_number,
    read_spec_file,
    read_toml,
    sweeps_dir,
)
from snnsweep.sweep.algorithms import get_algorithm

SECTIONS = ("sweep", "agent", "search", "optuna", "pruning", "execution", "presets")
SWEEP_KEYS = ("name", "kind", "algorithm", "description", "default_preset")
OPTUNA_KEYS = ("trials", "seeds", "sampler_seed", "startup_trials", "objectives", "concurrency")
PRUNING_KEYS = ("enabled", "grace_evals", "reduction_factor")
EXECUTION_KEYS = ("emulator_episodes",)
RANGE_KEYS = ("low", "high", "log")
# order matters: Optuna samples in this order, so the study's parameter names are stable
PARAMETERS = ("alpha", "beta", "threshold", "sim_time", "sigma", "encoding", "timing")
# the search decides these settings per trial; naming them in [agent] would say it twice
SEARCH_OWNED_SETTINGS = ("sim_time", "encoding", "timing", "network")
# objective name -> Optuna direction. return: mean final deterministic evaluation return over the
# trial's seeds; spikes: hidden-layer spikes per inference; energy: the emulator's estimate per inference
OBJECTIVES = {"return": "maximize", "spikes": "minimize", "energy": "minimize"}
# objective name -> the key of a trial's reports that carries it (the study's metric names)
METRICS = {"return": "eval_return", "spikes": "spikes_per_inference", "energy": "energy_nj_per_inference"}
UNHASHED = ("trials", "concurrency")  # budget and parallelism: not what a trial computes


@dataclass(frozen=True)
class Param:
    """One search dimension: a fixed value, a list of choices, or a (low, high) range."""

    name: str
    kind: str  # "fixed" | "choice" | "float" | "int"
    value: Any = None  # fixed
    choices: tuple[Any, ...] = ()
    low: float = 0.0
    high: float = 0.0
    log: bool = False


@dataclass(frozen=True)
class Pruning:
    enabled: bool = True
    grace_evals: int = 2  # no trial is stopped before its grace_evals-th evaluation
    reduction_factor: int = 3  # ASHA keeps the best 1/reduction_factor at each rung


@dataclass(frozen=True)
class OptunaSpec(SpecCommon):
    """A validated search spec with one preset applied."""

    params: dict[str, Param]  # beta absent when tied to alpha
    beta_tied: bool
    trials: int
    seeds: tuple[int, ...]
    sampler_seed: int
    startup_trials: int
    objectives: tuple[str, ...]
    concurrency: int  # 0: one trial per CPU of the cluster
    pruning: Pruning
    kind: str = "optuna"

    @property
    def spec_hash(self) -> str:
        doc = copy_without(self.resolved, "optuna", UNHASHED)
        return hashlib.sha256(json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()).hexdigest()

    @property
    def multi_objective(self) -> bool:
        return len(self.objectives) > 1

    @property
    def directions(self) -> list[str]:
        return [OBJECTIVES[o] for o in self.objectives]

    @property
    def metrics(self) -> list[str]:
        return [METRICS[o] for o in self.objectives]

    def with_overrides(self, trials: int | None = None, concurrency: int | None = None) -> OptunaSpec:
        """The same search with another trial budget or parallelism (neither changes the spec hash)."""
        changes: dict[str, Any] = {}
        params.check_option("--trials", trials)
        params.check_option("--concurrency", concurrency)  # >= 1: the spec's 0 (one per CPU) is the default
        if trials is not None:
            changes["trials"] = trials
        if concurrency is not None:
            changes["concurrency"] = concurrency
        if not changes:
            return self
        optuna = {**self.resolved.get("optuna", {}), **changes}
        return replace(self, resolved={**self.resolved, "optuna": optuna}, **changes)


def copy_without(doc: dict[str, Any], section: str, keys: tuple[str, ...]) -> dict[str, Any]:
    out = dict(doc)
    out[section] = {k: v for k, v in doc.get(section, {}).items() if k not in keys}
    return out


def _param(where: str, name: str, raw: Any) -> Param:
    if isinstance(raw, dict):
        check_keys(where, raw, RANGE_KEYS)
        if "low" not in raw or "high" not in raw:
            raise UserError(f"{where}: a range needs low and high")
        if params.PARAMETERS[name].choices:
            raise UserError(f"{where}: {name} takes a list of choices, not a range")
        integer = params.PARAMETERS[name].type is int
        low, high = (finite_number(f"{where}.{k}", raw[k], integer=integer) for k in ("low", "high"))
        log = raw.get("log", False)
        if not isinstance(log, bool):
            raise UserError(f"{where}.log: expected true or false, got {echo(log)}")
        if high < low:
            raise UserError(f"{where}: empty range (high {high} < low {low})")
        if log and low <= 0:
            raise UserError(f"{where}: a log range needs low > 0, got {low}")
        _check_value(where, name, low)
        _check_value(where, name, high)
        return Param(name, "int" if integer else "float", low=low, high=high, log=log)
    if isinstance(raw, list):
        if not raw:
            raise UserError(f"{where}: empty list of choices")
        if len(set(map(repr, raw))) != len(raw):
            raise UserError(f"{where}: repeated choices {echo(raw)}")
        for v in raw:
            _check_value(where, name, v)
        return Param(name, "choice", choices=tuple(raw)) if len(raw) > 1 else Param(name, "fixed", value=raw[0])
    _check_value(where, name, raw)
    return Param(name, "fixed", value=raw)


def _check_value(where: str, name: str, v: Any) -> None:
    params.PARAMETERS[name].check(where, v)  # the parameter table: range or choices


def _setting(where: str, section: str, key: str, value: Any) -> int:
    """An integer of [optuna], [pruning] or [execution], range-checked against params' table."""
    table = params.EXECUTION if section == "execution" else params.OPTUNA
    return int(params.check(f"{where}: {section}.{key}", value, table[key]))


def parse_optuna_spec(text: str, path: str = "<spec>", preset: str | None = None) -> OptunaSpec:
    """Validate TOML text into an OptunaSpec with `preset` applied (the file's default_preset if None)."""
    where = Path(path).name
    doc, chosen, default_preset, presets = apply_preset(where, read_toml(where, text), preset, SECTIONS)
    chosen = chosen or ""

    head = expect_table(f"{where}: [sweep]", doc.get("sweep", {}))
    check_keys(f"{where}: [sweep]", head, SWEEP_KEYS)
    for key in ("name", "kind", "algorithm"):
        if key not in head:
            raise UserError(f"{where}: [sweep] needs {key!r}")
    if head["kind"] != "optuna":
        raise UserError(f"{where}: sweep.kind is {echo(head['kind'])}; an Optuna search spec has kind \"optuna\"")
    if head["algorithm"] != "td3":
        raise UserError(f"{where}: sweep.algorithm {echo(head['algorithm'])}: Optuna searches train td3 (continuous control)")
    name = check_sweep_name(head["name"])

    agent = expect_table(f"{where}: [agent]", doc.get("agent", {}))
    for key in agent:
        if key in SEARCH_OWNED_SETTINGS:
            raise UserError(f"{where}: agent.{key} is decided per trial; set it in [search]")
    check_agent(f"{where}: agent", head["algorithm"], agent)

    search = expect_table(f"{where}: [search]", doc.get("search", {}))
    check_keys(f"{where}: [search]", search, PARAMETERS)
    for required in ("alpha", "threshold"):
        if required not in search:
            raise UserError(f"{where}: [search] needs {required!r}")
    beta_tied = search.get("beta") == "alpha"
    params = {
        p: _param(f"{where}: search.{p}", p, search[p])
        for p in PARAMETERS if p in search and not (p == "beta" and beta_tied)
    }

    opt = expect_table(f"{where}: [optuna]", doc.get("optuna", {}))
    check_keys(f"{where}: [optuna]", opt, OPTUNA_KEYS)
    seeds = opt.get("seeds", [0])
    if not isinstance(seeds, list) or not seeds:
        raise UserError(f"{where}: optuna.seeds must be a non-empty list of seeds")
    seeds = tuple(_setting(where, "optuna", "seeds", s) for s in seeds)
    if len(set(seeds)) != len(seeds):
        raise UserError(f"{where}: optuna.seeds has repeated seeds {list(seeds)}")
    objectives = opt.get("objectives", ["return"])
    if not isinstance(objectives, list) or not objectives or objectives[0] != "return":
        raise UserError(f"{where}: optuna.objectives must be a list starting with \"return\", got {echo(objectives)}")
    for o in objectives:
        if o not in OBJECTIVES:
            raise UserError(f"{where}: unknown objective {echo(o)}{did_you_mean(str(o), OBJECTIVES)}; expected one of {', '.join(OBJECTIVES)}")
    if len(set(objectives)) != len(objectives):
        raise UserError(f"{where}: optuna.objectives repeats an objective: {objectives}")

    prune_raw = expect_table(f"{where}: [pruning]", doc.get("pruning", {}))
    check_keys(f"{where}: [pruning]", prune_raw, PRUNING_KEYS)
    enabled = prune_raw.get("enabled", True)
    if not isinstance(enabled, bool):
        raise UserError(f"{where}: pruning.enabled: expected true or false, got {echo(enabled)}")
    pruning = Pruning(
        enabled=enabled and len(objectives) == 1,  # Optuna has no intermediate values for several objectives
        grace_evals=_setting(where, "pruning", "grace_evals", prune_raw.get("grace_evals", 2)),
        reduction_factor=_setting(where, "pruning", "reduction_factor", prune_raw.get("reduction_factor", 3)),
    )
    if pruning.enabled:
        defaults = get_algorithm(head["algorithm"]).default_settings()
        steps, every = agent.get("steps", defaults.steps), agent.get("eval_every", defaults.eval_every)
        if not 0 < every < steps:
            raise UserError(f"{where}: pruning needs evaluations during training: agent.eval_every = {every} must lie "
                            f"between 1 and agent.steps - 1 = {steps - 1} (or set pruning.enabled = false)")
    ex_raw = expect_table(f"{where}: [execution]", doc.get("execution", {}))
    check_keys(f"{where}: [execution]", ex_raw, EXECUTION_KEYS)
    execution = Execution(emulator_episodes=_setting(where, "execution", "emulator_episodes",
                                                     ex_raw.get("emulator_episodes", DEFAULT_EMULATOR_EPISODES)))
    if "energy" in objectives and execution.emulator_episodes == 0:
        raise UserError(f"{where}: the energy objective needs the emulator: set execution.emulator_episodes > 0")

    return OptunaSpec(
        name=name, algorithm=head["algorithm"], description=head.get("description", ""), preset=chosen,
        default_preset=default_preset, presets=presets, agent=dict(agent), params=params, beta_tied=beta_tied,
        trials=_setting(where, "optuna", "trials", opt.get("trials", 20)), seeds=seeds,
        sampler_seed=_setting(where, "optuna", "sampler_seed", opt.get("sampler_seed", 0)),
        startup_trials=_setting(where, "optuna", "startup_trials", opt.get("startup_trials", 10)),
        objectives=tuple(objectives),
        concurrency=_setting(where, "optuna", "concurrency", opt.get("concurrency", 0)),
        pruning=pruning, execution=execution, source=text, path=str(path),
        resolved={**doc, "sweep": {k: v for k, v in head.items() if k not in ("description", "default_preset")}},
    )


def load_optuna_spec(study: str | Path, preset: str | None = None) -> OptunaSpec:
    """`hopper` -> sweeps/optuna-hopper.toml (a path to a .toml file is used as is), validated."""
    study = str(study)
    path = find_spec(study, "grid") if study.endswith(".toml") else sweeps_dir() / f"optuna-{study}.toml"
    if not path.is_file():
        known = sorted(p.stem.removeprefix("optuna-") for p in sweeps_dir().glob("optuna-*.toml"))
        raise UserError(f"unknown study {echo(study)}{did_you_mean(study, known)}; available: {', '.join(known)}")
    return parse_optuna_spec(read_spec_file(path), str(path), preset)
