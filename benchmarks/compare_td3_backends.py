"""Does the native spiking actor learn as the torch actor does? Paired seeds, final returns.

Each arm trains the same members (snn-uniform, seeds 0..N-1, Table 2 membranes) as one population:
the native actor (the default on a CPU) and the torch actor (`native_actor = false`). The two agree
to float rounding at every update (tests/agents/test_td3_native.py), but RL amplifies rounding, so the
trajectories part after some hundred updates: what can be compared is the distribution of outcomes.
Reported per environment: the paired difference of the final evaluation's mean return (native -
torch) with its 95% interval, paired t and Wilcoxon p, and what the interval can exclude.

    .venv/bin/python benchmarks/compare_td3_backends.py --envs pendulum hopper --seeds 10 --steps 6000

Prints a JSON summary (also written to --json). Results: docs/BENCHMARKS.md, "compare_td3_backends.py".
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
import torch
from compare_bf16 import paired
from projection import emit

from snnsweep.agents.td3 import TD3Member, TD3Settings, train_population


def arm(env: str, seeds: int, steps: int, native: bool, episodes: int) -> dict:
    members = [TD3Member("snn-uniform", None, k) for k in range(seeds)]
    s = TD3Settings(env=env, steps=steps, eval_every=0, final_eval_episodes=episodes, native_actor=native)
    start = time.perf_counter()
    results = train_population(s, members)
    return {"metrics": [r.metric if r.status == "completed" else None for r in results],
            "backends": results[0].extra.get("backends"), "wall_s": time.perf_counter() - start}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="+", default=["pendulum", "hopper"])
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--steps", type=int, default=6_000, help="env steps per member (warm-up 1,000 included)")
    p.add_argument("--episodes", type=int, default=10, help="final evaluation episodes")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    out: dict = {"command": "python benchmarks/compare_td3_backends.py " + " ".join(sys.argv[1:] if argv is None else argv),
                 "date": time.strftime("%Y-%m-%d"), "loadavg_start": os.getloadavg()}
    for env in a.envs:
        native = arm(env, a.seeds, a.steps, True, a.episodes)
        reference = arm(env, a.seeds, a.steps, False, a.episodes)
        x, y = (np.array([np.nan if m is None else m for m in r["metrics"]], dtype=float) for r in (reference, native))
        out[env] = {"native": native, "torch": reference, "paired_native_minus_torch": paired(x, y)}
    out["loadavg_end"] = os.getloadavg()
    return emit(out, a.json)


if __name__ == "__main__":
    main()
