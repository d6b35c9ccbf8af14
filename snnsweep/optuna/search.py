"""Running an Optuna search of membrane parameters through Ray Tune: the driver.

One Optuna trial is one configuration (alpha, beta, threshold, T, sigma, encoding, timing) trained
for all the spec's seeds as ONE TD3 population; its value is the mean over the seeds (RL is noisy;
one seed is not evidence). Ray Tune runs the trials (the searcher: OptunaSearch, TPE seeded,
constant liar for concurrent trials) and prunes them with ASHA on the mean deterministic evaluation
return reported after every periodic evaluation. With several objectives (return vs spikes or
emulator energy per inference) the sampler is multi-objective TPE and nothing is pruned; the result
is a Pareto front. Everything is written by the driver process: the searcher (Optuna's tables) and
the recorder (ours); workers never open the database.

The parts, one job each: space.py (the search space and the sampler), trainable.py (the worker
side), study.py (the study in the results database and how our rows follow it), recorder.py (our
rows, from Tune's callbacks), tune_adapter.py (the searcher and ASHA's rung seeding: all use of
Ray's private attributes). Ctrl-C and SIGTERM follow snnsweep.sweep.interrupts, as a grid sweep's do.

Resume never trusts Tune's own restore (Ray issue 30861: a restored Tune run can silently lose the
searcher's state). Each run instead reopens the study from the database, fails trials a dead or
interrupted driver left RUNNING, and runs a fresh Tuner for only the remaining trial budget, with
a searcher over the loaded study (the sampler sees every earlier trial) and ASHA seeded with the
earlier trials' rung results.
"""
from __future__ import annotations

import contextlib
import logging
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ray import tune
from ray.tune.schedulers import ASHAScheduler, FIFOScheduler
from sqlalchemy import Engine

from snnsweep.agents.compiling import use_cache_under
from snnsweep.optuna.recorder import Recorder, SearchReporter
from snnsweep.optuna.space import any_params, n_reports, population_for
from snnsweep.optuna.spec import METRICS, OptunaSpec
from snnsweep.optuna.study import (
    SearchOutcome,
    fail_unfinished,
    finished_count,
    open_study,
    prepare,
    reconcile_rows,
    storage_for,
    summarize_study,
)
from snnsweep.optuna.trainable import train_trial
from snnsweep.optuna.tune_adapter import StudySearch, seed_asha_rungs
from snnsweep.sweep.core import claimed
from snnsweep.sweep.executors import RayExecutor
from snnsweep.sweep.interrupts import Interrupted, routed_to


class SearchInterrupted(Interrupted):
    """Ctrl-C: finished trials are in the study, unfinished ones were failed; the search can be resumed."""

    what = "search"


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
    use_cache_under(storage_dir)  # as a grid sweep: before Ray starts, so that its workers inherit the cache's place
    recorder = Recorder(engine, spec, sweep_id, study, checkpoint_dir, reporter, counts)
    if remaining > 0:
        _tune(spec, storage, study, name, remaining, address, recorder, device)
    return summarize_study(study, spec, name, url, sweep_id, recorder.trained_now, checkpoint_dir)


def _tune(spec: OptunaSpec, storage: Any, study: Any, name: str, remaining: int, address: str | None,
          recorder: Recorder, device: str | None) -> None:
    os.environ.setdefault("TUNE_DISABLE_AUTO_CALLBACK_LOGGERS", "1")  # the database is the record, not Tune's files
    os.environ.setdefault("TUNE_RESULT_BUFFER_LENGTH", "1")  # each evaluation reaches the scheduler at once
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")  # Tune's console tables: off (verbose=0); our reporter shows progress
    logging.getLogger("ray.tune").setLevel(logging.ERROR)  # no notes about Tune's result files, which we turn off
    settings = population_for(spec, any_params(spec), 0, []).settings
    if spec.pruning.enabled:
        scheduler = ASHAScheduler(
            time_attr="training_iteration", metric=METRICS["return"], mode="max", max_t=n_reports(settings),
            grace_period=min(spec.pruning.grace_evals, n_reports(settings)), reduction_factor=spec.pruning.reduction_factor,
        )
        seed_asha_rungs(scheduler, study)
    else:
        scheduler = FIFOScheduler()
    searcher = StudySearch(spec, storage, name, len(study.trials), recorder.guard, recorder.ended)
    recorder.searcher = searcher
    tune_dir = tempfile.mkdtemp(prefix="snnsweep-tune-")  # Tune's own state: never restored, removed after
    # from Ray's start to the settled study, Ctrl-C and SIGTERM go to the guard: only inside tuner.fit() does
    # a press stop at once; anywhere else it is noted and the search stops as soon as that step is done
    with _tune_sigint_off(), routed_to(recorder.guard):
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
    A press in here waits for the end (see interrupts.InterruptGuard); the third stops at once: None, and
    the next run settles the study before it trains."""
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


@contextlib.contextmanager
def _tune_sigint_off() -> Iterator[None]:
    """Tune's own SIGINT handling off (it lets trials end after the signal and would report them as
    results): the guard the driver routes Ctrl-C and SIGTERM to decides instead."""
    before = os.environ.get("TUNE_DISABLE_SIGINT_HANDLER")
    os.environ["TUNE_DISABLE_SIGINT_HANDLER"] = "1"
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("TUNE_DISABLE_SIGINT_HANDLER", None)
        else:
            os.environ["TUNE_DISABLE_SIGINT_HANDLER"] = before
