"""TD3 throughput on one core: env-steps/s including learning, spiking actor (400/300, T = 5), Hopper-v5.

Measures, in one process so that compared figures share the machine's load (alternating rounds,
the best round of each kept):
  * populations of 10 spiking members (5 seeds x snn-uniform/snn-random): the native actor (the
    default on a CPU) and the torch actor, eager and with the losses compiled; 10 ANN members;
    one spiking member alone; where the processor has bf16 matrix units, bf16 matmuls beside the
    native actor (the critics in bf16), with the torch actor, and for 10 ANN members;
  * where the time of a native population step goes (environment, acting, replay, critic loss,
    backward passes, Adam, target update), as shares of the step;
  * the floor: the critics' and the actor's dense products per member-step at the batched-matmul
    rate measured here at the critics' shapes (the products that no kernel can skip);
  * with --study, the paper presets' wall time on this machine, projected from short runs through
    the real `snnsweep td3 <env>` path (Ray, two workers): each population's per-step learning cost,
    its evaluation cost per evaluated env step (episodes assumed full length: an upper bound) and its
    set-up, scaled to the paper's 1e6 steps, the populations scheduled longest first over the workers.

    .venv/bin/python benchmarks/bench_td3.py --threads 1                  # throughput, ~5 min
    .venv/bin/python benchmarks/bench_td3.py --threads 1 --study hopper   # + the Hopper paper preset
    .venv/bin/python benchmarks/bench_td3.py --study all --no-throughput  # the four environments' presets
    .venv/bin/python benchmarks/bench_td3.py --quick                      # smoke run

Prints a JSON summary (also written to --json). Results: docs/BENCHMARKS.md, "bench_td3.py".
bf16 matmuls are measured only where the processor has bf16 matrix units (snnsweep.agents.hardware).
"""
from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from projection import emit, longest_first

from snnsweep.agents import hardware
from snnsweep.agents.td3 import TD3Member, TD3Population, TD3Settings

ROOT = Path(__file__).resolve().parents[1]
SPIKING_10 = [TD3Member(v, None, s) for v in ("snn-uniform", "snn-random") for s in range(5)]
ANN_10 = [TD3Member("ann", None, s) for s in range(10)]
PAPER_STEPS = 1_000_000
STUDY_ENVS = ("pendulum", "hopper", "halfcheetah", "ant")


def machine() -> dict:
    return {"cpu": hardware.cpu_model(), "cores": os.cpu_count(), "isa": hardware.cpu_isa(), "torch": torch.__version__,
            "threads": torch.get_num_threads(), "python": platform.python_version()}


def make_population(members, a, native: bool, compile_: bool, dtype: str = "float32") -> TD3Population:
    s = TD3Settings(env=a.env, steps=10 * (a.warmup + a.steps), warmup_steps=a.warmup, eval_every=0,
                    replay_size=a.warmup + 4 * a.steps, matmul_dtype=dtype, compile=compile_, native_actor=native)
    return TD3Population(s, members, device=a.device)


class PhaseClock:
    """Wall time per phase of a population's steps: wraps the population's methods (benchmark only)."""

    PHASES = {"environment": ("env", "step"), "act": (None, "act"), "replay write": ("replay", "add"),
              "replay sample": ("replay", "sample"), "critic loss": (None, "critic_loss"),
              "Adam (critics)": ("critic_opt", "step"), "actor loss and backward": (None, "native_actor_step"),
              "Adam (actor)": ("actor_opt", "step"), "target update": (None, "update_targets")}

    def __init__(self, pop: TD3Population) -> None:
        self.seconds = dict.fromkeys(self.PHASES, 0.0)
        for phase, (owner, name) in self.PHASES.items():
            obj = pop if owner is None else getattr(pop, owner)
            setattr(obj, name, self._timed(phase, getattr(obj, name)))

    def _timed(self, phase, fn):
        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[phase] += time.perf_counter() - start
        return timed


def time_steps(pop: TD3Population, a, clock: PhaseClock | None = None) -> float:
    """Seconds per population step over `a.steps` learning steps (after warm-up and two untimed updates)."""
    while pop.env_steps < a.warmup + 2:
        pop.step()
    if clock is not None:
        clock.seconds = dict.fromkeys(clock.seconds, 0.0)
    start = time.perf_counter()
    for _ in range(a.steps):
        pop.step()
    return (time.perf_counter() - start) / a.steps


def throughput(a) -> dict:
    """Aggregate env-steps/s of each variant, best of `a.rounds` alternating rounds."""
    variants = {
        "spiking10_native_eager": (SPIKING_10, True, False),
        "spiking10_native_compiled": (SPIKING_10, True, True),
        "spiking10_torch_eager": (SPIKING_10, False, False),
        "spiking10_torch_compiled": (SPIKING_10, False, True),
        "ann10_eager": (ANN_10, True, False),
        "ann10_compiled": (ANN_10, True, True),
        "spiking1_native_eager": (SPIKING_10[:1], True, False),
    }
    if a.no_compile:
        variants = {k: v for k, v in variants.items() if not v[2]}
    if hardware.bf16_matmul_units(torch.device(a.device).type):
        # bf16 beside the native actor: the critics' (and ANN actors') products in bf16, the spiking actor exact
        variants["spiking10_native_bf16_compiled"] = (SPIKING_10, True, True)
        variants["spiking10_torch_bf16_compiled"] = (SPIKING_10, False, True)
        variants["ann10_bf16_compiled"] = (ANN_10, True, True)
    pops = {}
    for name, (members, native, compile_) in variants.items():
        pops[name] = make_population(members, a, native, compile_, "bfloat16" if "bf16" in name else "float32")
        while pops[name].env_steps < a.warmup + 2:  # compile (or load the cache) before any clock runs
            pops[name].step()
    best: dict[str, float] = {}
    for _ in range(a.rounds):
        for name, pop in pops.items():
            per_step = time_steps(pop, a)
            best[name] = min(best.get(name, per_step), per_step)
    out = {name: len(variants[name][0]) / s for name, s in best.items()}  # aggregate env-steps/s
    out["compile_s"] = {name: pop.compile_s for name, pop in pops.items() if pop.compiled}
    for pop in pops.values():
        pop.close()
    return out


def phases(a, native: bool = True, compile_: bool = True, dtype: str = "float32") -> dict:
    """Shares of a spiking population step per phase (the rest: the critics' and the torch actor's backward)."""
    pop = make_population(SPIKING_10, a, native, compile_, dtype)
    clock = PhaseClock(pop)
    per_step = time_steps(pop, a, clock)
    pop.close()
    total = per_step * a.steps
    shares = {k: v / total for k, v in clock.seconds.items() if v > 0}
    shares["critic backward and the rest"] = max(0.0, 1.0 - sum(shares.values()))
    return {"ms_per_population_step": per_step * 1e3, "shares": {k: round(v, 4) for k, v in shares.items()}}


def bmm_rate(shapes, repeats: int, dtype: torch.dtype = torch.float32) -> float:
    """Measured batched-matmul FLOP/s (median of `repeats`) over the critics' three product shapes."""
    rates = []
    for m, k, n, batch in shapes:
        x, w = torch.randn(batch, m, k, dtype=dtype), torch.randn(batch, k, n, dtype=dtype)
        for _ in range(3):
            torch.bmm(x, w)
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            torch.bmm(x, w)
            times.append(time.perf_counter() - start)
        rates.append(2 * m * k * n * batch / float(np.median(times)))
    return float(np.median(rates))


def floor(a, obs_dim: int = 11, act_dim: int = 3, hidden=(400, 300), batch: int = 100, updates: int = 4,
          encoded: int = 22, members: int = 10) -> dict:
    """The dense FLOPs of one member-step at the measured batched-matmul rate (critics: target, online
    forward and backward, the actor loss's Q1 pass and input gradients; actor: its input products and the
    backward's dL/d spikes product through the second layer), as ms per member-step and env-steps/s."""
    sizes = [obs_dim + act_dim, *hidden, 1]
    layers = list(zip(sizes[:-1], sizes[1:]))
    macs = sum(i * o for i, o in layers)
    first = layers[0][0] * layers[0][1]
    critic = batch * (2 * macs + 2 * (macs + macs + macs - first) + 0.5 * (macs + macs))
    actor_in = batch * encoded * hidden[0] * (1 + 0.5 * 3)  # target actor, then per actor update: forward, recompute, grad W0
    actor_back = 0.5 * batch * updates * hidden[0] * hidden[1]
    flops = 2 * (critic + actor_in + actor_back)
    shapes = [(batch, hidden[0], hidden[1], 2 * members), (hidden[0], batch, hidden[1], 2 * members),
              (batch, hidden[1], hidden[0], 2 * members)]
    rate = bmm_rate(shapes, repeats=20 if not a.quick else 3)
    ms = flops / rate * 1e3
    out = {"dense_gflop_per_member_step": flops / 1e9, "bmm_gflops_measured": rate / 1e9,
           "floor_ms_per_member_step": ms, "floor_env_steps_per_s": 1e3 / ms}
    if hardware.bf16_matmul_units(torch.device(a.device).type):  # the critics' products in bf16 (the actor's stay fp32)
        rate16 = bmm_rate(shapes, repeats=20 if not a.quick else 3, dtype=torch.bfloat16)
        actor = 2 * (actor_in + actor_back)
        ms16 = ((flops - actor) / rate16 + actor / rate) * 1e3
        out.update({"bmm_gflops_measured_bf16": rate16 / 1e9, "floor_ms_per_member_step_bf16_critics": ms16,
                    "floor_env_steps_per_s_bf16_critics": 1e3 / ms16})
    return out


# -- the paper presets, projected through the real `snnsweep td3` path ------------------------------

def study(env: str, a) -> dict:
    """Run td3-<env>.toml's paper grid at a short budget through `snnsweep td3` and project the paper preset."""
    spec = ROOT / "snnsweep" / "sweeps" / f"td3-{env}.toml"
    work = Path(tempfile.mkdtemp(prefix=f"bench-td3-{env}-"))
    bench = work / f"td3-{env}-bench.toml"
    steps = a.study_steps
    # the paper preset's populations (population_size) and compiled losses (its budget compiles them)
    bench.write_text(spec.read_text() + f"\n[presets.bench]\nagent = {{ steps = {steps}, eval_every = {steps // 2}, "
                     "final_eval_episodes = 10 }\nexecution = { emulator_episodes = 0, compile = true }\n")
    cmd = [sys.executable, "-m", "snnsweep.cli", "td3", str(bench), "--preset", "bench", "--db", str(work / "bench.db"),
           "--storage", str(work / "storage"), "--dashboards", str(work / "dashboards"), "--workers", str(a.workers)]
    start = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "RAY_USAGE_STATS_ENABLED": "0"})
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"snnsweep td3 {env} failed: {done.stderr.strip().splitlines()[-1:]}")
    return {"short_wall_s": wall, **project(env, work / "bench.db", steps, a.workers)}


def project(env: str, db: Path, steps: int, workers: int) -> dict:
    """The paper preset's wall time from a short run of its populations (`study`): each population's
    set-up and warm-up as measured, its learning cost per step times the paper's learning steps, its
    evaluation cost per evaluated env step times the paper's evaluations at full episode length (an
    upper bound: short runs end early), the populations longest first over the workers."""
    from snnsweep.results import load_trials

    df = load_trials(str(db), f"td3-{env}-bench")
    warmup, evals, max_len = 1_000, PAPER_STEPS // 5_000 - 1, 200 if env == "pendulum" else 1_000
    populations: dict[tuple, dict] = {}  # a population's members share one timing record
    for extra in df["extra"]:
        t = extra["timings"]
        pop = populations.setdefault(tuple(sorted(t.items())), {**t, "members": 0, "compiled": extra["compiled"],
                                                                "matmul_dtype": extra["matmul_dtype"]})
        pop["members"] += 1
    out = []
    for p in populations.values():
        # the first updates (compiling, or loading the cache) once; the steps after them scale with the budget
        learn_step = p["learn_s"] / p["learn_steps"]
        eval_s = p["eval_s"] / max(p["eval_env_steps"], 1) * evals * 10 * max_len * p["members"]
        final_s = p["final_eval_s"] / max(p["final_eval_env_steps"], 1) * 100 * max_len * p["members"]
        learn_s = learn_step * (PAPER_STEPS - warmup)
        out.append({"members": p["members"], "compiled": p["compiled"], "matmul_dtype": p["matmul_dtype"],
                    "ms_per_member_step": learn_step / p["members"] * 1e3, "first_updates_s": p["first_updates_s"],
                    "paper_h": (p["setup_s"] + p["warmup_s"] + p["first_updates_s"] + learn_s + eval_s + final_s) / 3600,
                    "paper_learning_h": learn_s / 3600, "paper_evaluation_h_at_most": (eval_s + final_s) / 3600})
    return {"env": env, "short_steps": steps, "populations": out, "workers": workers,
            "projected_paper_h": longest_first([p["paper_h"] for p in out], workers)}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=100, help="timed learning steps per measurement and round")
    p.add_argument("--warmup", type=int, default=200, help="untimed random-action steps before (>= batch size)")
    p.add_argument("--rounds", type=int, default=3, help="alternating rounds (the best of each variant is kept)")
    p.add_argument("--env", default="hopper")
    p.add_argument("--quick", action="store_true", help="smoke run: 10 timed steps, one round")
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--no-compile", action="store_true", help="skip the compiled measurements")
    p.add_argument("--no-throughput", action="store_true", help="only the --study projections")
    p.add_argument("--study", nargs="*", default=None, help="project the paper presets of these envs ('all': the four)")
    p.add_argument("--study-steps", type=int, default=3_000, help="env steps per member of the short study runs")
    p.add_argument("--workers", type=int, default=2, help="Ray workers of the study runs")
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    if a.quick:
        a.steps, a.warmup, a.rounds, a.study_steps = 10, 120, 1, 1_500
    if a.threads:
        torch.set_num_threads(a.threads)
    r: dict = {"command": "python benchmarks/bench_td3.py " + " ".join(sys.argv[1:] if argv is None else argv),
               "date": time.strftime("%Y-%m-%d"), "machine": machine(), "loadavg_start": os.getloadavg()}
    if not a.no_throughput:
        r["aggregate_env_steps_per_s"] = throughput(a)
        r["phases_native_compiled"] = phases(a)
        if hardware.fast_matmul_dtype(torch.device(a.device).type) == "bfloat16":  # the default path here
            r["phases_native_bf16_compiled"] = phases(a, dtype="bfloat16")
        r["floor"] = floor(a)
        best = max(v for k, v in r["aggregate_env_steps_per_s"].items() if k.startswith("spiking10_"))
        r["spiking10_best_vs_floor"] = best / r["floor"]["floor_env_steps_per_s"]
    if a.study is not None:
        envs = STUDY_ENVS if a.study in ([], ["all"]) else a.study
        r["study"] = {env: study(env, a) for env in envs}
    r["loadavg_end"] = os.getloadavg()
    return emit(r, a.json)


if __name__ == "__main__":
    main()
