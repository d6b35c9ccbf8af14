"""What runs on a worker: train one population, then score its spiking members on the emulator.

Workers never open the database: they return plain data (MemberResult per member, the emulator's
dict where one was computed, the host name), and the driver records it. So the same function runs
in-process (inline executor), on the local Ray instance and on a remote cluster.
"""
from __future__ import annotations

import socket
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from snnsweep.agents.hardware import cpu_model
from snnsweep.sweep.algorithms import get_algorithm
from snnsweep.sweep.populations import Population

Progress = Callable[[int, int], None]


@dataclass
class WorkerOutcome:
    """One member's result as it travels back to the driver."""

    result: Any  # snnsweep.agents.common.MemberResult
    host: str
    emulator: dict[str, Any] | None = None  # snnsweep.emulator's score dict, or {"error": ...}; both carry emulator_wall_s
    notices: tuple[str, ...] = ()  # what the worker noticed while training (a fallback): the driver shows them


def run_population(
    pop: Population, threads: int = 1, progress: Progress | None = None, device: str | None = None
) -> list[WorkerOutcome]:
    import torch  # in the worker: the driver imports this module (through the executors) and never trains

    torch.set_num_threads(max(1, threads))  # one thread per task: tasks, not threads, fill the CPUs
    from snnsweep.agents import compiling

    algo = get_algorithm(pop.algorithm)
    seen = len(compiling.NOTICES)
    resume = {"snapshot_path": pop.snapshot} if pop.snapshot is not None else {}
    results = algo.load().train_population(pop.settings, pop.members(), progress=progress, device=device, **resume)
    host = worker_host()
    for r in results:  # float results depend on the processor's extensions: each trial says which it ran on
        r.extra["cpu"] = cpu_model()
    scores = emulator_scores(pop, results, device)
    notices = tuple(compiling.NOTICES[seen:])
    return [WorkerOutcome(r, host, s, notices) for r, s in zip(results, scores, strict=True)]


def worker_host() -> str:
    """The host name, plus the Ray node's IP inside a Ray task: nodes can share a host name (a
    loopback test cluster, some container setups), and the trial row should say which node trained it."""
    host = socket.gethostname()
    ray = sys.modules.get("ray")  # never import Ray just to ask (the inline executor runs without it)
    if ray is not None and ray.is_initialized():
        host = f"{host}/{ray.util.get_node_ip_address()}"
    return host


def emulator_config(pop: Population, i: int) -> Any:
    """Everything the emulator needs to rebuild member i's network besides its weights: its plan's
    parameters, as `snnsweep emulate` reads them back from the trial's row (snnsweep.emulator.ScoreConfig)."""
    from snnsweep.emulator.score import ScoreConfig  # torch and gymnasium: in the worker only (see run_population)

    plan = pop.plans[i]
    env_id = getattr(pop.settings, get_algorithm(pop.algorithm).env_field)
    return ScoreConfig.for_trial(pop.algorithm, env_id, plan.sim_time, plan.timing, plan.encoding)


def emulator_scores(pop: Population, results: list[Any], device: str | None) -> list[dict[str, Any] | None]:
    """Score every completed spiking member of the population on the emulator, as one batch.

    Every dict (score or error) carries `emulator_wall_s`, the wall time of this population's whole
    scoring (checkpoint loading, conversion, all rollouts), and `emulator_members`, how many members
    it scored: a sweep's emulator time is the sum over its scored trials of the ratio.
    """
    out: list[dict[str, Any] | None] = [None] * len(results)
    if pop.emulator_episodes <= 0:
        return out
    from snnsweep.agents.common import load_state_dict_bytes  # torch: in the worker only (see run_population)
    from snnsweep.emulator.score import prepare_member, score_prepared

    start = time.perf_counter()
    ready: list[tuple[int, Any]] = []
    for i, res in enumerate(results):
        if pop.plans[i].network != "snn" or res.status != "completed" or res.checkpoint is None:
            continue
        try:  # one member that cannot be scored must not stop the others
            ready.append((i, prepare_member(load_state_dict_bytes(res.checkpoint), emulator_config(pop, i))))
        except Exception as exc:
            out[i] = scoring_error(exc)
    if ready:
        try:
            scores = score_prepared([m for _, m in ready], pop.emulator_episodes, device=device)
        except Exception as exc:  # a scoring failure must not lose the trained results
            scores = [scoring_error(exc)] * len(ready)
        for (i, _), score in zip(ready, scores, strict=True):
            out[i] = dict(score)
    wall = time.perf_counter() - start
    scored = [d for d in out if d is not None]
    for d in scored:
        d.update(emulator_wall_s=wall, emulator_members=len(scored))
    return out


def scoring_error(exc: Exception) -> dict[str, Any]:
    return {"error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc(limit=5)}
