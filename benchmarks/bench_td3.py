"""TD3 throughput: env-steps/s including learning, spiking actor (400/300, T = 5) on Hopper-v5.

Measures, in one process so the ratios share the machine's load:
  * one member (snn-uniform) alone;
  * a population of 10 (5 seeds x snn-uniform/snn-random) trained together, against the same 10
    members trained one by one (aggregate env-steps/s = 10 x steps / total time);
  * fp32 against bf16 matmuls for the population, eager and with both losses compiled
    (`TD3Settings.compile`; compilation happens in the untimed steps and is reported apart).
Each measurement runs `--warmup` steps of random actions (not timed), then times `--steps`
learning steps (env step + actor inference + one critic update, actor/targets every 2nd).

    .venv/bin/python benchmarks/bench_td3.py            # full (a few minutes on 2 cores)
    .venv/bin/python benchmarks/bench_td3.py --quick    # smoke run
    .venv/bin/python benchmarks/bench_td3.py --pendulum-learning   # also: bf16 vs fp32 learning on Pendulum

Prints a JSON summary (also written to --json if given). Results: docs/BENCHMARKS.md, TD3 section.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time

import numpy as np
import torch
from compare_bf16 import paired

from snnsweep.agents.td3 import TD3Member, TD3Population, TD3Settings, train_population

PUBLISHED_SNN_STEPS_PER_S = 77.0  # the published code, spiking actor, Hopper-v5, measured on a 2-core Intel Xeon VM (AMX)


def steps_per_second(members, steps: int, warmup: int, dtype: str, device: str, compile_: bool = False,
                     timings: dict | None = None) -> float:
    s = TD3Settings(env="hopper", steps=warmup + steps + 1, warmup_steps=warmup, eval_every=0,
                    replay_size=warmup + steps + 1, matmul_dtype=dtype, compile=compile_)
    pop = TD3Population(s, members, device=device)
    for _ in range(warmup + 2):  # random actions, then two updates (allocations, compilation) before the clock starts
        pop.step()
    start = time.perf_counter()
    for _ in range(steps):
        pop.step()
    elapsed = time.perf_counter() - start
    if timings is not None:
        timings["compile_s"] = pop.compile_s
    pop.close()
    return steps / elapsed


def pendulum_learning(steps: int, seeds: int, device: str) -> dict:
    """bf16 against fp32 matmuls, paired by seed: final evaluation return (10 episodes) of spiking actors
    (snn-uniform, 400/300) on Pendulum, `seeds` members per precision trained as one compiled population."""
    out: dict = {"steps": steps, "seeds": seeds}
    members = [TD3Member("snn-uniform", None, k) for k in range(seeds)]
    for dtype in ("float32", "bfloat16"):
        s = TD3Settings(env="pendulum", steps=steps, eval_every=0, final_eval_episodes=10, matmul_dtype=dtype,
                        compile=True)
        start = time.perf_counter()
        res = train_population(s, members, device=device)
        out[dtype] = {"metrics": [r.metric for r in res], "wall_s": time.perf_counter() - start}
    fp32, bf16 = (np.array([np.nan if m is None else m for m in out[d]["metrics"]], dtype=float)
                  for d in ("float32", "bfloat16"))
    out["paired"] = paired(fp32, bf16)  # bf16 - fp32 over the seeds where both members completed
    return out


def throughput(a: argparse.Namespace) -> dict:
    """The env-steps/s measurements (module docstring)."""
    seeds = range(5)
    population = [TD3Member(v, None, s) for v in ("snn-uniform", "snn-random") for s in seeds]
    r = {"machine": f"{platform.node()} {platform.processor() or platform.machine()}, torch {torch.__version__}, "
                    f"{torch.get_num_threads()} threads",
         "steps_timed": a.steps}
    one = steps_per_second([population[0]], a.steps, a.warmup, "float32", a.device)
    r["one_member_fp32"] = one
    one_by_one_times = [1.0 / steps_per_second([m], a.steps, a.warmup, "float32", a.device) for m in population]
    r["ten_one_by_one_aggregate_fp32"] = len(population) / sum(one_by_one_times)
    for dtype in ("float32", "bfloat16"):
        pop = steps_per_second(population, a.steps, a.warmup, dtype, a.device)
        r[f"population10_per_member_{dtype}"] = pop
        r[f"population10_aggregate_{dtype}"] = pop * len(population)
    if not a.no_compile:
        for dtype in ("float32", "bfloat16"):
            timings: dict = {}
            pop = steps_per_second(population, a.steps, a.warmup, dtype, a.device, compile_=True, timings=timings)
            r[f"population10_aggregate_{dtype}_compiled"] = pop * len(population)
            r[f"compile_s_{dtype}"] = timings["compile_s"]
            r[f"speedup_{dtype}_compiled_vs_fp32_eager_population"] = pop * len(population) / r["population10_aggregate_float32"]
    r["speedup_population_vs_one_by_one_fp32"] = r["population10_aggregate_float32"] / r["ten_one_by_one_aggregate_fp32"]
    r["speedup_bf16_vs_fp32_population"] = r["population10_aggregate_bfloat16"] / r["population10_aggregate_float32"]
    r["aggregate_vs_published_77"] = r["population10_aggregate_float32"] / PUBLISHED_SNN_STEPS_PER_S
    r["loadavg_end"] = os.getloadavg()
    return r


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=200, help="timed learning steps per measurement")
    p.add_argument("--warmup", type=int, default=200, help="untimed random-action steps before (>= batch size)")
    p.add_argument("--quick", action="store_true", help="smoke run: 20 timed steps")
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--pendulum-learning", type=int, nargs="?", const=6000, default=0,
                   help="also compare fp32/bf16 learning on Pendulum for N env steps (default 6000)")
    p.add_argument("--pendulum-seeds", type=int, default=10, help="paired seeds of the Pendulum comparison")
    p.add_argument("--pendulum-only", action="store_true", help="run only the Pendulum comparison")
    p.add_argument("--cold-cache", action="store_true",
                   help="compile against an empty inductor cache (a fresh temp folder): the first-call times are cold")
    p.add_argument("--no-compile", action="store_true", help="skip the compiled population measurements")
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    if a.quick:
        a.steps, a.warmup = 20, 120
    if a.threads:
        torch.set_num_threads(a.threads)
    if a.cold_cache:
        os.environ["TORCHINDUCTOR_CACHE_DIR"] = tempfile.mkdtemp(prefix="bench-td3-inductor-")
    r = {"command": "python benchmarks/bench_td3.py " + " ".join(sys.argv[1:] if argv is None else argv)}
    if not a.pendulum_only:
        r.update(throughput(a))
    if a.pendulum_learning or a.pendulum_only:
        r["pendulum_learning"] = pendulum_learning(a.pendulum_learning or 6000, a.pendulum_seeds, a.device)
    text = json.dumps(r, indent=2)
    print(text)
    if a.json:
        with open(a.json, "w") as f:
            f.write(text + "\n")
    return r


if __name__ == "__main__":
    main()
