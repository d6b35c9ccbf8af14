"""The worker side of a search: the Tune trainable that trains one Optuna trial as one population.

After every periodic evaluation the trainable reports the mean deterministic evaluation return over
the seeds (what ASHA prunes on); its final report carries every objective as the mean over the seeds
(METRICS: return, spikes per inference, emulator energy per inference), or why the trial failed, and
under PAYLOAD the members' pickled results, which the driver's recorder pops and writes. Workers never
open the database.
"""
from __future__ import annotations

import math
import pickle
import socket
from typing import Any

import numpy as np
from ray import tune

from snnsweep.optuna.space import population_for
from snnsweep.optuna.spec import METRICS, OptunaSpec
from snnsweep.sweep.algorithms import get_algorithm
from snnsweep.sweep.populations import Population
from snnsweep.sweep.worker import WorkerOutcome, emulator_scores

PAYLOAD = "_outcomes"  # key of the final report that carries the members' results (popped by the driver)
NOTICES = "_notices"  # key of every report: the notices the worker gave since its last report, one a line (the driver shows them)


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
    import torch  # in the worker only: the driver, which imports this module to hand it to Tune, never trains

    from snnsweep.agents import compiling

    torch.set_num_threads(1)  # one trial per CPU: trials, not threads, fill the cluster
    seen = len(compiling.NOTICES)

    def new_notices() -> str:  # Ray drops a worker's stderr (log_to_driver=False): reports carry them, one a line
        nonlocal seen
        fresh, seen = "\n".join(compiling.NOTICES[seen:]), len(compiling.NOTICES)
        return fresh

    number = int(config["optuna_trial"])
    pop = population_for(spec, config, number, [])
    algo = get_algorithm(pop.algorithm).load()

    def on_eval(env_steps: int, returns: list[float]) -> None:
        finite = [r for r in returns if math.isfinite(r)]
        tune.report({**dict.fromkeys(METRICS.values(), math.nan),  # Tune wants every objective in every report
                     "eval_return": float(np.mean(finite)) if finite else math.nan, "env_steps": int(env_steps),
                     "final": False, NOTICES: new_notices()})

    results = algo.train_population(pop.settings, pop.members(), device=device, on_eval=on_eval)
    host = socket.gethostname()
    outcomes = [WorkerOutcome(r, host, s) for r, s in zip(results, emulator_scores(pop, results, device), strict=True)]
    report = summarise(spec, pop, outcomes)
    report["env_steps"] = max((o.result.env_steps for o in outcomes), default=0)
    report[PAYLOAD] = pickle.dumps(outcomes)
    report[NOTICES] = new_notices()
    tune.report(report)
