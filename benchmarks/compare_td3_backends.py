"""Do TD3's fast paths learn as their references do? Paired seeds, final returns.

Each arm trains the same members (snn-uniform, seeds 0..N-1, Table 2 membranes) as one population.
`--compare actor` (the default): the native actor (the default on a CPU) against the torch actor
(`native_actor = false`). `--compare bf16`: bf16 matmuls (the critics' products in bf16 beside the
exact native actor) against float32, both with the native actor; only where the processor has bf16
matrix units. Each pair agrees to float (or bf16) rounding at every update (tests/agents/
test_td3_native.py), but RL amplifies rounding, so the trajectories part after some hundred updates:
what can be compared is the distribution of outcomes. Reported per environment: the paired difference
of the final evaluation's mean return (fast - reference) with its 95% interval, paired t and
Wilcoxon p, and what the interval can exclude.

    .venv/bin/python benchmarks/compare_td3_backends.py --envs pendulum hopper --seeds 10 --steps 6000
    .venv/bin/python benchmarks/compare_td3_backends.py --compare bf16 --envs hopper --seeds 10 --steps 15000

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

from snnsweep.agents import hardware
from snnsweep.agents.td3 import TD3Member, TD3Settings, train_population

# per comparison: (fast arm, reference arm), each (name, native actor, matmul dtype)
COMPARISONS = {"actor": (("native", True, "float32"), ("torch", False, "float32")),
               "bf16": (("bf16", True, "bfloat16"), ("fp32", True, "float32"))}


def arm(env: str, seeds: int, steps: int, native: bool, episodes: int, dtype: str = "float32") -> dict:
    members = [TD3Member("snn-uniform", None, k) for k in range(seeds)]
    s = TD3Settings(env=env, steps=steps, eval_every=0, final_eval_episodes=episodes, native_actor=native,
                    matmul_dtype=dtype)
    start = time.perf_counter()
    results = train_population(s, members)
    return {"metrics": [r.metric if r.status == "completed" else None for r in results],
            "backends": results[0].extra.get("backends"), "wall_s": time.perf_counter() - start}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--compare", choices=sorted(COMPARISONS), default="actor")
    p.add_argument("--envs", nargs="+", default=["pendulum", "hopper"])
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--steps", type=int, default=6_000, help="env steps per member (warm-up 1,000 included)")
    p.add_argument("--episodes", type=int, default=10, help="final evaluation episodes")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    if a.compare == "bf16" and not hardware.bf16_matmul_units("cpu"):
        raise SystemExit("compare_td3_backends.py: --compare bf16 needs a processor with bf16 matrix units "
                         f"({' or '.join(hardware.BF16_CPU_FLAGS)}); this one has none")
    torch.set_num_threads(a.threads)
    out: dict = {"command": "python benchmarks/compare_td3_backends.py " + " ".join(sys.argv[1:] if argv is None else argv),
                 "date": time.strftime("%Y-%m-%d"), "loadavg_start": os.getloadavg()}
    (fast_name, *fast), (ref_name, *ref) = COMPARISONS[a.compare]
    for env in a.envs:
        fast_arm = arm(env, a.seeds, a.steps, fast[0], a.episodes, fast[1])
        reference = arm(env, a.seeds, a.steps, ref[0], a.episodes, ref[1])
        x, y = (np.array([np.nan if m is None else m for m in r["metrics"]], dtype=float) for r in (reference, fast_arm))
        out[env] = {fast_name: fast_arm, ref_name: reference, f"paired_{fast_name}_minus_{ref_name}": paired(x, y)}
    out["loadavg_end"] = os.getloadavg()
    return emit(out, a.json)


if __name__ == "__main__":
    main()
