"""Do bf16 matmuls, or the native update, change DQN learning outcomes beyond seed noise? (not a throughput benchmark)

For each configuration, trains the same seeds twice as one population each, and compares the two
arms per seed. `--arms precision` (the default): fp32 against bf16 matmuls (fp32 state, master
weights and optimiser), each on its default path (fp32: the native update; bf16: the torch path,
compiled at these sizes). `--arms update`: the torch path (`native_update = false`, compiled)
against the native update, both fp32. Per seed (paired): the paper's metric (max 100-episode
average), solved or not, and episodes to solve. Reports the mean paired difference with its 95%
confidence interval (what the comparison can exclude), a paired t-test, a Wilcoxon signed-rank
test, the effect size (Cohen's d of the paired differences) and an exact McNemar test on
solved / not solved.

    .venv/bin/python benchmarks/compare_bf16.py                      # 20 seeds x 2 configurations x 300 episodes
    .venv/bin/python benchmarks/compare_bf16.py --seeds 6 --episodes 200 --configs published
    .venv/bin/python benchmarks/compare_bf16.py --arms update --first-seed 20 --configs published  # 20 more seeds
    .venv/bin/python benchmarks/compare_bf16.py --arms update         # torch path against the native update
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch
from scipy import stats

from snnsweep.agents.dqn import DQNMember, DQNSettings, train_population
from snnsweep.snn import Membrane

# name -> (membrane, simulation time, encoding)
CONFIGS = {
    "published": (Membrane(0.5, 0.5, 0.2), 3, "one-neuron"),  # the published notebook's configuration
    "two-neuron-t5": (Membrane(0.7, 0.7, 0.3), 5, "two-neuron"),  # a longer, two-neuron grid point
}
# arms -> (name a, settings a), (name b, settings b): the paired difference is b - a
ARMS = {
    "precision": (("float32", {"matmul_dtype": "float32"}), ("bfloat16", {"matmul_dtype": "bfloat16"})),
    "update": (("torch", {"native_update": False}), ("native", {"native_update": True})),
}


def paired(a: np.ndarray, b: np.ndarray) -> dict[str, float | int]:
    """Paired comparison of b - a over the pairs where both are defined."""
    ok = ~(np.isnan(a) | np.isnan(b))
    d = b[ok] - a[ok]
    n = int(ok.sum())
    if n < 2:
        return {"pairs": n}
    sd = float(np.std(d, ddof=1))
    half = float(stats.t.ppf(0.975, n - 1) * sd / np.sqrt(n))
    out = {"pairs": n, "mean_a": float(a[ok].mean()), "mean_b": float(b[ok].mean()), "mean_difference": float(d.mean()),
           "ci95": [float(d.mean() - half), float(d.mean() + half)], "sd_difference": sd,
           "cohens_d": float(d.mean() / sd) if sd > 0 else 0.0,
           "paired_t_p": float(stats.ttest_rel(b[ok], a[ok]).pvalue) if sd > 0 else 1.0}
    out["wilcoxon_p"] = float(stats.wilcoxon(d).pvalue) if np.any(d != 0) else 1.0
    return out


def mcnemar(a: np.ndarray, b: np.ndarray) -> dict[str, float | int]:
    """Exact McNemar test on solved (True/False) pairs: only discordant pairs carry information."""
    only_a, only_b = int(np.sum(a & ~b)), int(np.sum(~a & b))
    n = only_a + only_b
    p = float(stats.binomtest(only_a, n, 0.5).pvalue) if n else 1.0
    return {"solved_a": int(a.sum()), "solved_b": int(b.sum()), "only_a": only_a, "only_b": only_b, "p": p}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=0, help="seeds first-seed .. first-seed + seeds - 1")
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--configs", default=",".join(CONFIGS), help=f"of {', '.join(CONFIGS)}")
    ap.add_argument("--arms", choices=tuple(ARMS), default="precision")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", help="also write the results to this file")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    report = {"seeds": args.seeds, "first_seed": args.first_seed, "episodes": args.episodes, "arms": args.arms, "configs": {}}
    arms = ARMS[args.arms]
    for name in args.configs.split(","):
        membrane, sim_time, encoding = CONFIGS[name]
        members = [DQNMember(membrane, seed=s) for s in range(args.first_seed, args.first_seed + args.seeds)]
        runs = {}
        for dtype, choice in arms:
            t = time.perf_counter()
            settings = DQNSettings(episodes=args.episodes, sim_time=sim_time, encoding=encoding, **choice)
            results = train_population(settings, members)
            runs[dtype] = {
                "metric": np.array([np.nan if r.metric is None else r.metric for r in results]),
                "solved": np.array([bool(r.solved) for r in results]),
                "to_solve": np.array([np.nan if r.episodes_to_solve is None else r.episodes_to_solve for r in results],
                                     dtype=float),
                "wall_s": time.perf_counter() - t, "compiled": all(r.extra["compiled"] for r in results),
                "update": results[0].extra["update"],
            }
            print(f"{name} {dtype}: metric {np.round(runs[dtype]['metric'], 1).tolist()} "
                  f"({runs[dtype]['wall_s']:.0f} s, compiled {runs[dtype]['compiled']}, update {runs[dtype]['update']})",
                  flush=True)
        a, b = runs[arms[0][0]], runs[arms[1][0]]
        report["configs"][name] = {
            "membrane": vars(membrane), "sim_time": sim_time, "encoding": encoding,
            "metric": paired(a["metric"], b["metric"]), "episodes_to_solve": paired(a["to_solve"], b["to_solve"]),
            "solved": mcnemar(a["solved"], b["solved"]),
            "per_seed": {dt: {k: np.asarray(v).tolist() for k, v in r.items() if k in ("metric", "to_solve", "solved")}
                         for dt, r in runs.items()},
            "wall_s": {dt: r["wall_s"] for dt, r in runs.items()}, "compiled": {dt: r["compiled"] for dt, r in runs.items()},
            "update": {dt: r["update"] for dt, r in runs.items()},
        }
        print(json.dumps({k: v for k, v in report["configs"][name].items() if k != "per_seed"}), flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(report, fh, indent=2)


if __name__ == "__main__":
    main()
