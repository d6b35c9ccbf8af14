"""Optuna searches of membrane parameters through Ray Tune: the study, the trainable, the driver loop.

One Optuna trial is one configuration (alpha, beta, threshold, T, sigma, encoding, timing) trained
for all the spec's seeds as ONE TD3 population; its value is the mean over the seeds (RL is noisy;
one seed is not evidence). Ray Tune runs the trials (`OptunaSearch`, TPE seeded, constant liar for
concurrent trials) and prunes them with ASHA on the mean deterministic evaluation return reported
after every periodic evaluation. With several objectives (return vs spikes or emulator energy per
inference) the sampler is multi-objective TPE and nothing is pruned; the result is a Pareto front.

Storage: the study lives in the results database itself (Optuna's RDB storage on the same URL;
study name = sweep name), so `optuna-dashboard <db url>` shows it. Our `snn_trials` rows (one per
seed) carry the Optuna trial number in `index` and `extra["optuna_trial"]`; the Optuna trial
carries our row ids in its user attribute `snn_trial_ids`. Everything is written by the driver
process: the searcher (Optuna's tables) and a Tune callback (ours, through snnsweep.results.store);
workers never open the database.

Resume never trusts Tune's own restore (Ray issue 30861: a restored Tune run can silently lose the
searcher's state). Each run instead reopens the study from the database, fails trials a dead or
interrupted driver left RUNNING, and runs a fresh Tuner for only the remaining trial budget, with
a searcher over the loaded study (the sampler sees every earlier trial). The sampler's seed is
`sampler_seed + len(study.trials)`, so a resumed run does not replay the first run's random draws.
"""
from __future__ import annotations

import contextlib
import logging
import math
import os
import pickle
import shutil
import signal
import socket
import sys
import tempfile
import threading
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from sqlalchemy import Engine

from snnsweep.errors import UserError
from snnsweep.optuna.spec import OptunaSpec, Param
from snnsweep.results import store
from snnsweep.results.store import TrialEnd
from snnsweep.sweep.algorithms import get_algorithm
from snnsweep.sweep.core import FORCE_PRESSES, Interrupted, claimed, default_sweep_name, trial_records, trial_row
from snnsweep.sweep.grid import TrialPlan
from snnsweep.sweep.populations import Population, settings_for

KIND = "optuna"
PAYLOAD = "_outcomes"  # key of the final report that carries the members' results (popped by the driver)
INTERRUPTED = "interrupted"  # user attribute of an Optuna trial that a stopped driver left unfinished
METRICS = {"return": "eval_return", "spikes": "spikes_per_inference", "energy": "energy_nj_per_inference"}


class SearchReporter(Protocol):
    """Live progress of a search; the CLI's is a rich progress line, tests pass None."""

    def start(self, sweep: str, total: int, done: int) -> None: ...
    def update(self, done: int, pruned: int, failed: int, running: int, best: float | None) -> None: ...
    def stop(self) -> None: ...


class SearchInterrupted(Interrupted):
    """Ctrl-C: finished trials are in the study, unfinished ones were failed; the search can be resumed."""

    what = "search"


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


# ---------------------------------------------------------------------------------------------
# The search space
# ---------------------------------------------------------------------------------------------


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


# ---------------------------------------------------------------------------------------------
# The worker side: one Optuna trial = one population, reported to Tune
# ---------------------------------------------------------------------------------------------


def spikes_per_inference(result: Any, settings: Any) -> float:
    """Hidden-layer spikes per action: firing rate (per neuron per simulation step) x width x T."""
    rates = result.firing_rates or []
    return float(sum(r * w * settings.sim_time for r, w in zip(rates, settings.hidden)))


def energy_per_inference(emulator: dict[str, Any] | None) -> float:
    """The emulator's energy estimate per inference (NaN when the member was not scored)."""
    if not emulator or "error" in emulator:
        return math.nan
    energy = emulator.get("energy_total_nj")  # snnsweep.emulator.score: chip + host input, nJ per inference (an estimate)
    return float(energy) if isinstance(energy, (int, float)) else math.nan


def summarise(spec: OptunaSpec, pop: Population, outcomes: list[Any]) -> dict[str, Any]:
    """The final report of a trial: every objective as the mean over the seeds, or why it failed."""
    failed = [o.result.error or "failed" for o in outcomes if o.result.status != "completed"]
    report: dict[str, Any] = {"final": True, "failed": "; ".join(failed) if failed else ""}
    values = {
        "return": [o.result.metric for o in outcomes],
        "spikes": [spikes_per_inference(o.result, pop.settings) for o in outcomes],
        "energy": [energy_per_inference(o.emulator) for o in outcomes],
    }
    for objective, metric in METRICS.items():
        v = [x for x in values[objective] if x is not None and math.isfinite(x)]
        report[metric] = float(np.mean(v)) if v and not failed else math.nan
    if not failed and any(not math.isfinite(report[METRICS[o]]) for o in spec.objectives):
        report["failed"] = "an objective could not be computed: " + ", ".join(
            o for o in spec.objectives if not math.isfinite(report[METRICS[o]]))
    return report


def train_trial(config: dict[str, Any], spec: OptunaSpec, device: str | None = None) -> None:
    """Tune function trainable: train the trial's seeds as one population, report after each evaluation."""
    import torch
    from ray import tune

    from snnsweep.sweep.worker import WorkerOutcome, emulator_scores

    torch.set_num_threads(1)  # one trial per CPU: trials, not threads, fill the cluster
    number = int(config["optuna_trial"])
    pop = population_for(spec, config, number, [])
    algo = get_algorithm(pop.algorithm).load()

    def on_eval(env_steps: int, returns: list[float]) -> None:
        finite = [r for r in returns if math.isfinite(r)]
        tune.report({**dict.fromkeys(METRICS.values(), math.nan),  # Tune wants every objective in every report
                     "eval_return": float(np.mean(finite)) if finite else math.nan, "env_steps": int(env_steps),
                     "final": False})

    results = algo.train_population(pop.settings, pop.members(), device=device, on_eval=on_eval)
    host = socket.gethostname()
    outcomes = [WorkerOutcome(r, host, s) for r, s in zip(results, emulator_scores(pop, results, device), strict=True)]
    report = summarise(spec, pop, outcomes)
    report["env_steps"] = max((o.result.env_steps for o in outcomes), default=0)
    report[PAYLOAD] = pickle.dumps(outcomes)
    tune.report(report)


# ---------------------------------------------------------------------------------------------
# The driver side: study, searcher, recorder
# ---------------------------------------------------------------------------------------------


def make_sampler(spec: OptunaSpec, n_existing: int) -> Any:
    import optuna

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        return optuna.samplers.TPESampler(
            seed=spec.sampler_seed + n_existing, n_startup_trials=spec.startup_trials, multivariate=True,
            constant_liar=True,  # concurrent trials: pretend running ones scored badly, so they differ
        )


def storage_for(url: str) -> Any:
    """Optuna's RDB storage on our database URL; it creates and migrates only Optuna's own tables."""
    import optuna

    kwargs: dict[str, Any] = {}
    if url.startswith("sqlite"):
        kwargs = {"connect_args": {"timeout": 30}}  # wait for our writer instead of "database is locked"
    return optuna.storages.RDBStorage(url, engine_kwargs=kwargs)


def open_study(spec: OptunaSpec, storage: Any, name: str) -> Any:
    """Load the sweep's study or create it; refuse one whose objectives differ from the spec's."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(storage=storage, study_name=name, directions=spec.directions, load_if_exists=True)
    have = [d.name.lower() for d in study.directions]
    if have != spec.directions:
        raise UserError(f"study {name!r} in the database optimises {have}, the spec asks for {spec.directions}; "
                        "use another --name")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        study.set_metric_names([METRICS[o] for o in spec.objectives])  # names on optuna-dashboard's axes
    return study


def fail_unfinished(study: Any) -> list[int]:
    """Trials a stopped or killed driver left RUNNING/WAITING become FAIL (marked interrupted); their numbers."""
    from optuna.trial import TrialState

    numbers = []
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING, TrialState.WAITING)):
        study._storage.set_trial_user_attr(t._trial_id, INTERRUPTED, True)
        study._storage.set_trial_state_values(t._trial_id, TrialState.FAIL)
        numbers.append(t.number)
    return numbers


def finished_count(study: Any) -> tuple[int, int, int]:
    """(completed, pruned, failed) trials; interrupted trials are not counted (they did not finish)."""
    from optuna.trial import TrialState

    c = p = f = 0
    for t in study.get_trials(deepcopy=False):
        if t.state == TrialState.COMPLETE:
            c += 1
        elif t.state == TrialState.PRUNED:
            p += 1
        elif t.state == TrialState.FAIL and not t.user_attrs.get(INTERRUPTED):
            f += 1
    return c, p, f


def make_searcher(spec: OptunaSpec, storage: Any, name: str, n_existing: int, recorder: Recorder) -> Any:
    """OptunaSearch over the study already in `storage` (create_study(load_if_exists=True) inside), telling
    `recorder` of every trial end it tells the study, inside the recorder's interrupt guard."""
    from optuna.trial import TrialState
    from ray.tune.search.optuna import OptunaSearch

    metrics = [METRICS[o] for o in spec.objectives]
    modes = ["max" if d == "maximize" else "min" for d in spec.directions]

    class StudySearch(OptunaSearch):
        """Our reading of a trial's end: a stop before the final report is PRUNED (Ray's OptunaSearch would
        tell COMPLETE with the last intermediate value); a failed member fails the trial. The Optuna trial
        number travels in the config, and intermediate values are keyed by environment steps."""

        def suggest(self, trial_id: str) -> dict | None:
            config = super().suggest(trial_id)
            if isinstance(config, dict):
                config["optuna_trial"] = self._ot_trials[trial_id].number
            return config

        def on_trial_result(self, trial_id: str, result: dict) -> None:
            if self._multi or trial_id in self._completed_trials or result.get("final"):
                return
            value = result.get(self._metrics[0])
            if value is not None and math.isfinite(value):
                self._ot_trials[trial_id].report(float(value), int(result.get("env_steps", 0)))

        def on_trial_complete(self, trial_id: str, result: dict | None = None, error: bool = False) -> None:
            with self._guard.section():  # the study and our rows change together: a Ctrl-C cannot split them
                # after Ctrl-C a trial's end is not its result: it stays RUNNING and is failed as interrupted
                if not self._guard.flag.is_set() and self.tell(trial_id, result, error):
                    self._on_end(trial_id, error)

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
                state, values = TrialState.COMPLETE, [float(result[m]) for m in self._metrics]
            else:
                self.on_trial_result(trial_id, result)  # the stopping result is the last intermediate value
                state = TrialState.PRUNED
            self._ot_study.tell(ot_trial, values if values is None or self._multi else values[0], state=state)
            self._completed_trials.add(trial_id)
            return True

        @property
        def _multi(self) -> bool:
            return len(self._metrics) > 1

        def __getstate__(self) -> dict:  # Tune pickles its searcher (never restored here): leave the driver's parts out
            return {k: v for k, v in self.__dict__.items() if k not in ("_guard", "_on_end")}

        def save_to_dir(self, checkpoint_dir: str, session_str: str = "default") -> None:
            pass  # the study in the database is the searcher's state; Tune's copy is never restored (issue 30861)

    searcher = StudySearch(
        define_space(spec), metric=metrics if spec.multi_objective else metrics[0],
        mode=modes if spec.multi_objective else modes[0], sampler=make_sampler(spec, n_existing),
        study_name=name, storage=storage,
    )
    searcher._metrics, searcher._guard, searcher._on_end = metrics, recorder.guard, recorder.ended
    recorder.searcher = searcher
    return searcher


@dataclass
class _Live:
    number: int
    pop: Population
    tune_trial: Any = None  # Tune's Trial: where a failed worker's error is
    curve: list[list[float]] = field(default_factory=list)  # [env_steps, mean eval return]


class Recorder:
    """Tune callback in the driver: our snn_trials rows (created when a trial starts, filled when it
    ends: completed, failed, pruned), progress counts and the best value so far."""

    def __init__(self, engine: Engine, spec: OptunaSpec, sweep_id: int, study: Any, checkpoint_dir: Path,
                 reporter: SearchReporter | None, counts: tuple[int, int, int]) -> None:
        self.engine, self.spec, self.sweep_id, self.study = engine, spec, sweep_id, study
        self.checkpoint_dir, self.reporter = checkpoint_dir, reporter
        self.completed, self.pruned, self.failed = counts
        self.live: dict[str, _Live] = {}
        self.interrupted = threading.Event()  # set on Ctrl-C / SIGTERM: later trial ends are not results
        self.guard = InterruptGuard(self.interrupted)
        self.searcher: Any = None  # the StudySearch that tells the study (make_searcher sets it)
        self.trained_now = 0
        self.best = _best_value(study, spec)
        self.sign = 1.0 if spec.directions[0] == "maximize" else -1.0

    def callback(self) -> Any:
        from ray import tune

        class _Callback(tune.Callback):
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

        cb = _Callback()
        cb.recorder = self
        return cb

    def started(self, trial_id: str, config: dict[str, Any], tune_trial: Any = None) -> None:
        number = int(config["optuna_trial"])
        pop = population_for(self.spec, config, number, [])
        rows = [dict(
            **trial_row(self.spec.algorithm, pop.settings, p, index=number, key=row_key(number, p), population=pop.label),
            extra={"optuna_trial": number, "study": self.study.study_name},
        ) for p in pop.plans]
        pop.trial_ids = store.start_trials(self.engine, self.sweep_id, rows)
        self.study._storage.set_trial_user_attr(_trial_id_of(self.study, number), "snn_trial_ids", pop.trial_ids)
        self.live[trial_id] = _Live(number, pop, tune_trial)
        self._progress()

    def result(self, trial_id: str, result: dict[str, Any]) -> None:
        payload = result.pop(PAYLOAD, None)  # Tune allows callbacks to edit the result: keep it out of its state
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


def _error_text(trial: Any) -> str:
    path = getattr(trial, "error_file", None) if trial is not None else None
    try:
        lines = [ln for ln in Path(path).read_text().splitlines() if ln.strip()] if path else []
    except OSError:
        lines = []
    return f"trial failed: {lines[-1] if lines else 'worker error'}"


def _trial_id_of(study: Any, number: int) -> int:
    return study._storage.get_trial_id_from_study_id_trial_number(study._study_id, number)


def _best_value(study: Any, spec: OptunaSpec) -> float | None:
    if spec.multi_objective:
        return None
    try:
        return float(study.best_value)
    except ValueError:  # no completed trial yet
        return None


def reconcile_rows(engine: Engine, sweep_id: int, study: Any, interrupted: list[int]) -> None:
    """Bring our rows in line with the study, the record of how each trial ended: rows of the trials
    failed as `interrupted` become failed, saying so; rows still pending/running of trials that the study
    has as pruned or failed (a driver killed between the two writes) take that end."""
    from optuna.trial import TrialState

    ends = {t.number: _end_of(t, study.study_name)
            for t in study.get_trials(deepcopy=False, states=(TrialState.PRUNED, TrialState.FAIL))
            if not t.user_attrs.get(INTERRUPTED)}
    store.settle_open_trials(engine, sweep_id, failed=interrupted, ends=ends, error=(
        "interrupted: the driver stopped before the trial finished (not counted; a new trial takes its place)"))


def _end_of(t: Any, study_name: str) -> TrialEnd:
    """What our rows of a pruned or failed Optuna trial say: its end, its curve of mean evaluation returns."""
    from optuna.trial import TrialState

    curve = [[int(k), float(v)] for k, v in sorted(t.intermediate_values.items())]
    pruned = t.state == TrialState.PRUNED
    return TrialEnd(
        status="pruned" if pruned else "failed",
        error=None if pruned else str(t.user_attrs.get("error") or "trial failed (its error was not recorded)"),
        env_steps=curve[-1][0] if curve else 0,
        extra={"optuna_trial": t.number, "study": study_name, "mean_eval_curve": curve},
        finished_at=t.datetime_complete,
    )


# ---------------------------------------------------------------------------------------------
# Running a search
# ---------------------------------------------------------------------------------------------


def prepare(engine: Engine, spec: OptunaSpec, name: str | None = None) -> tuple[int, str]:
    from snnsweep.spec import check_sweep_name

    name = check_sweep_name(name or default_sweep_name(spec))
    sweep_id = store.create_or_verify_sweep(
        engine, name=name, kind=KIND, algorithm=spec.algorithm, preset=spec.preset, spec_path=spec.path,
        spec_toml=spec.source, spec_json=spec.resolved, spec_hash=spec.spec_hash, trials=[],
    )
    store.set_trial_budget(engine, sweep_id, spec.trials)
    return sweep_id, name


def run_search(
    engine: Engine, spec: OptunaSpec, storage_dir: Path, url: str, *, name: str | None = None,
    address: str | None = None, reporter: SearchReporter | None = None, device: str | None = None,
) -> SearchOutcome:
    """Run (or continue) the search until `spec.trials` trials have finished; one writer: this process."""
    sweep_id, name = prepare(engine, spec, name)
    # a Ctrl-C before Tune runs, or a refused study, releases it as failed; a failed release raises (as before)
    with claimed(engine, sweep_id, resumable=(SearchInterrupted,)):
        return _search(engine, spec, storage_dir, url, sweep_id, name, address, reporter, device)


def _search(engine: Engine, spec: OptunaSpec, storage_dir: Path, url: str, sweep_id: int, name: str,
            address: str | None, reporter: SearchReporter | None, device: str | None) -> SearchOutcome:
    storage = storage_for(url)
    study = open_study(spec, storage, name)
    reconcile_rows(engine, sweep_id, study, fail_unfinished(study))
    counts = finished_count(study)
    remaining = spec.trials - sum(counts)
    checkpoint_dir = storage_dir / "checkpoints" / name
    recorder = Recorder(engine, spec, sweep_id, study, checkpoint_dir, reporter, counts)
    if remaining > 0:
        _tune(spec, storage, study, name, remaining, address, recorder, device)
    return summarize_study(study, spec, name, url, sweep_id, recorder.trained_now, checkpoint_dir)


def seed_asha_rungs(scheduler: Any, study: Any) -> int:
    """On resume, give ASHA the rung results of the study's finished trials, as an uninterrupted search
    would have recorded them, so the first trials after a resume are pruned against the earlier ones.

    Tune's scheduler state, like its searcher's, is never restored (Ray issue 30861): the Optuna storage
    is the record. A rung at milestone m holds a trial's m-th report, i.e. its m-th intermediate value
    (intermediate values are keyed by environment steps, one per periodic evaluation). Returns the
    number of entries seeded.
    """
    from optuna.trial import TrialState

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


def _tune(spec: OptunaSpec, storage: Any, study: Any, name: str, remaining: int, address: str | None,
          recorder: Recorder, device: str | None) -> None:
    os.environ.setdefault("TUNE_DISABLE_AUTO_CALLBACK_LOGGERS", "1")  # the database is the record, not Tune's files
    os.environ.setdefault("TUNE_RESULT_BUFFER_LENGTH", "1")  # each evaluation reaches the scheduler at once
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")  # Tune's console tables: off (verbose=0); our reporter shows progress
    logging.getLogger("ray.tune").setLevel(logging.ERROR)  # no notes about Tune's result files, which we turn off
    from ray import tune
    from ray.tune.schedulers import ASHAScheduler, FIFOScheduler

    from snnsweep.sweep.executors import RayExecutor

    settings = population_for(spec, _any_params(spec), 0, []).settings
    if spec.pruning.enabled:
        scheduler = ASHAScheduler(
            time_attr="training_iteration", metric=METRICS["return"], mode="max", max_t=n_reports(settings),
            grace_period=min(spec.pruning.grace_evals, n_reports(settings)), reduction_factor=spec.pruning.reduction_factor,
        )
        seed_asha_rungs(scheduler, study)
    else:
        scheduler = FIFOScheduler()
    searcher = make_searcher(spec, storage, name, len(study.trials), recorder)
    tune_dir = tempfile.mkdtemp(prefix="snnsweep-tune-")  # Tune's own state: never restored, removed after
    # from Ray's start to the settled study, Ctrl-C and SIGTERM go to the guard: only inside tuner.fit() does
    # a press stop at once; anywhere else it is noted and the search stops as soon as that step is done
    with _interrupts_raise(recorder.guard):
        try:
            ray_session = RayExecutor(address)  # the embedded local instance (or the cluster): same rules as grids
        except BaseException:
            shutil.rmtree(tune_dir, ignore_errors=True)
            raise
        try:
            concurrency = spec.concurrency or ray_session.slots
            resources: dict[str, float] = {"cpu": 1}
            if device and device.startswith("cuda"):  # Ray hides GPUs from actors that do not ask for one
                resources["gpu"] = 1.0 / concurrency
            trainable = tune.with_resources(tune.with_parameters(train_trial, spec=spec, device=device), resources)
            if recorder.reporter is not None:
                recorder.reporter.start(name, spec.trials, recorder.completed + recorder.pruned + recorder.failed)
            tuner = tune.Tuner(
                trainable,
                tune_config=tune.TuneConfig(search_alg=searcher, scheduler=scheduler, num_samples=remaining,
                                            max_concurrent_trials=concurrency, reuse_actors=True),
                run_config=tune.RunConfig(name=name, storage_path=tune_dir, verbose=0, callbacks=[recorder.callback()],
                                          log_to_file=False),
            )
            if not recorder.interrupted.is_set():  # not pressed while Ray started
                with recorder.guard.raising():
                    tuner.fit()
        except KeyboardInterrupt:
            recorder.interrupted.set()  # handled below: whatever did not finish is failed as interrupted
        finally:
            unfinished = _stop(ray_session, tune_dir, study, recorder)
    done = sum(finished_count(study))
    if unfinished is None or unfinished or done < spec.trials:
        raise SearchInterrupted(name, done, spec.trials)


def _stop(ray_session: Any, tune_dir: str, study: Any, recorder: Recorder) -> list[int] | None:
    """Stop Ray, then fail what did not finish (the study's trials and our rows); the numbers failed.
    A press in here waits for the end (see InterruptGuard); the third stops at once: None, and the next
    run settles the study before it trains."""
    unfinished = None
    try:
        if recorder.reporter is not None:
            recorder.reporter.stop()
        try:
            ray_session.shutdown()
        finally:
            shutil.rmtree(tune_dir, ignore_errors=True)
        unfinished = fail_unfinished(study)
        reconcile_rows(recorder.engine, recorder.sweep_id, study, unfinished)
    except KeyboardInterrupt:
        recorder.interrupted.set()
    return unfinished


class InterruptGuard:
    """Ctrl-C / SIGTERM in the driver: set `flag`; raise KeyboardInterrupt at once only inside `raising()`
    (Tune's fit) and outside a section (a trial's end written to the study and to our rows), where it waits
    for the section's end, so that the study and our rows never disagree about a trial (one pruned, the
    other still running). Anywhere else (Ray starting or stopping, the study being settled: cut half-way,
    Ray can abort the driver in C++, and the resume hint would never be said) a press is noted and waits;
    the third press raises at once."""

    def __init__(self, flag: threading.Event) -> None:
        self.flag, self.depth, self.pending, self.armed, self.presses = flag, 0, False, False, 0

    def interrupt(self, signum: int = signal.SIGINT, frame: Any = None) -> None:  # noqa: ARG002
        self.flag.set()
        self.presses += 1
        if self.presses >= FORCE_PRESSES:
            raise KeyboardInterrupt
        if self.armed and self.presses == 1:
            if self.depth:
                self.pending = True
                return
            raise KeyboardInterrupt
        left = FORCE_PRESSES - self.presses
        print(f"interrupt: stopping once Ray has stopped and the study is settled (Ctrl-C {left} more "
              f"time{'s' if left > 1 else ''} to stop at once)", file=sys.stderr)

    @contextlib.contextmanager
    def raising(self) -> Iterator[None]:
        self.armed = True
        try:
            yield
        finally:
            self.armed = False

    @contextlib.contextmanager
    def section(self) -> Iterator[None]:
        self.depth += 1
        try:
            yield
        finally:
            self.depth -= 1
            if not self.depth and self.pending:
                self.pending = False
                if self.armed:
                    raise KeyboardInterrupt


@contextlib.contextmanager
def _interrupts_raise(guard: InterruptGuard) -> Iterator[None]:
    """Ctrl-C and SIGTERM go to `guard` (instead of Tune's own SIGINT handling, which lets trials end
    after the signal and would report them as results)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    handler = guard.interrupt

    before = os.environ.get("TUNE_DISABLE_SIGINT_HANDLER")
    os.environ["TUNE_DISABLE_SIGINT_HANDLER"] = "1"
    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, h in previous.items():
            signal.signal(sig, h)
        if before is None:
            os.environ.pop("TUNE_DISABLE_SIGINT_HANDLER", None)
        else:
            os.environ["TUNE_DISABLE_SIGINT_HANDLER"] = before


def _any_params(spec: OptunaSpec) -> dict[str, Any]:
    """Some point of the space (its lower ends): the settings that do not depend on the point come from it."""
    point = {}
    for p in spec.params.values():
        point[p.name] = p.value if p.kind == "fixed" else p.choices[0] if p.kind == "choice" else p.low
    if spec.beta_tied:
        point["beta"] = point["alpha"]
    return point


def summarize_study(study: Any, spec: OptunaSpec, name: str, url: str, sweep_id: int, trained_now: int | None,
                    checkpoint_dir: Path | None = None) -> SearchOutcome:
    from optuna.trial import TrialState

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


def load_study(url: str, name: str) -> Any:
    """The study of an optuna sweep, read with the Optuna API (what optuna-dashboard shows)."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    try:
        return optuna.load_study(study_name=name, storage=storage_for(url))
    except KeyError:
        raise UserError(f"the database has no Optuna study named {name!r}") from None


def spec_of_sweep(engine: Engine, name: str) -> OptunaSpec:
    """The spec an optuna sweep was created from (stored TOML and preset), hash-checked."""
    from snnsweep.optuna.spec import parse_optuna_spec

    sweep = store.sweep_by_name(engine, name)
    if sweep.kind != KIND:
        raise UserError(f"sweep {name!r} is a {sweep.kind} sweep, not an Optuna search")
    spec = parse_optuna_spec(sweep.spec_toml, sweep.spec_path or f"{name}.toml", sweep.preset or None)
    if spec.spec_hash != sweep.spec_hash:
        raise UserError(f"sweep {name!r}: its stored spec no longer validates to the same hash; "
                        "start it again under a new --name")
    return spec.with_overrides(trials=sweep.n_trials) if sweep.n_trials else spec
