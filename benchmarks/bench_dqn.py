"""Population DQN throughput on CartPole: batched against one-by-one, achieved GFLOP/s against the bmm peak.

For every population size P and simulation time T it trains a real population (grid-like
membranes, distinct seeds) with `snnsweep.agents.dqn.DQNPopulation.step` — action selection,
vectorised CartPole, replay, one batched update every 4 steps, target copies — after a warm-up
that fills the replay past one batch (so learning is on) and finishes any compilation, and reports:

- env-steps/s and member-updates/s of the whole training loop (all members together), per second
  of this process's CPU time (the wall clock is recorded too; on a shared machine it mostly
  measures the other jobs);
- speed-up: that throughput over running the same members one after another as P = 1
  populations (the P = 1 rate measured on two different members in the same run, extrapolated
  linearly: P members one by one take P times as long as one);
- ms per batched update and its achieved GFLOP/s: matmul FLOPs of the update (online forward,
  target forward, online backward) over the update's time, against the best batched-matmul
  rate measured at the update's own shapes ([P,128,64]x[P,64,64] and the weight-gradient
  [P,64,128]x[P,128,64]) in the same dtype in the same run.
Variants: the native update (`snnsweep.agents.native_update`, the default for fp32 on a CPU), and
the torch path's fp32 / bf16 matmuls, eager / torch.compile (compile time reported separately).

Whenever P = 121 is among the sizes (as in `make bench`; `--no-project` turns it off) it also
prints the projected wall time of the paper's whole grid at these steady-state rates
(benchmarks/projection.py): per (T, encoding) a 121-member population takes 121 x its env-steps
per member at 1,000 episodes (from the reproduction's exports) over the P = 121 rate (cost per member-step interpolated linearly in T
between the measured times), times its tail inflation (the plane's members leave as they finish;
below a working set of `member_chunk` members the per-member cost rises towards the measured
P = 1 cost), plus compile and emulator time; 16 populations longest first on the cores. Beside it,
the floor of any implementation that does the update's dense products: the grid's matmul work alone
(every member's updates, one per 4 env-steps, at `update_flops`) at the bmm peak measured here. The
native update does not do them (a product with binary spikes is a sum of the weight rows of the
neurons that fired), so it can run below that floor.

    .venv/bin/python benchmarks/bench_dqn.py                      # the full grid
    .venv/bin/python benchmarks/bench_dqn.py --sizes 1,121 --times 3 --variants fp32-eager,fp32-compile
    .venv/bin/python benchmarks/bench_dqn.py --json out.json
    .venv/bin/python benchmarks/bench_dqn.py --sizes 1,121 --times 3,5,7,10 --variants fp32-compile --project
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from projection import (
    ENCODINGS,
    FULL_SIZE_RUNS,
    PAPER_MEMBERS,
    TIMES,
    longest_first,
    paper_steps,
    tail_inflation,
)

from snnsweep.agents.dqn import DQNMember, DQNPopulation, DQNSettings
from snnsweep.agents.hardware import cpu_model
from snnsweep.snn import Membrane

BATCH, HIDDEN, OBS, ACTIONS = 128, (64, 64), 4, 2  # the paper's CartPole DQN shapes
# name -> (matmul dtype, compile, native update); "fp32-native" is the default path (the native
# update and action selection: nothing compiles), the others the torch path's update
VARIANTS = {"fp32-native": ("float32", True, True),
            "fp32-eager": ("float32", False, False), "fp32-compile": ("float32", True, False),
            "bf16-eager": ("bfloat16", False, False), "bf16-compile": ("bfloat16", True, False)}


def update_flops(sim_time: int) -> int:
    """Matmul FLOPs of one member's update: online forward + target forward + online backward."""
    h1, h2 = HIDDEN
    updates = sim_time - 1
    # the injected current and the closed-form readout are one product per inference, layer 2 one per update
    forward = 2 * BATCH * (OBS * h1 + updates * h1 * h2 + h2 * ACTIONS)
    # dW everywhere, dX past layer 1
    backward = 2 * BATCH * OBS * h1 + updates * 2 * (2 * BATCH * h1 * h2) + 2 * (2 * BATCH * h2 * ACTIONS)
    return 2 * forward + backward


def cpu_time() -> float:
    """This process's CPU seconds: on a machine shared with other jobs, a fairer clock than the wall."""
    return time.process_time()


def bmm_peak(members: int, dtype: torch.dtype, reps: int) -> float:
    """Best GFLOP/s (per CPU second) of torch.bmm at the update's dominant shapes."""
    best = 0.0
    for (m, k, n) in ((BATCH, HIDDEN[0], HIDDEN[1]), (HIDDEN[0], BATCH, HIDDEN[1])):
        a = torch.randn(members, m, k).to(dtype)
        b = torch.randn(members, k, n).to(dtype)
        for _ in range(3):
            torch.bmm(a, b)
        t = cpu_time()
        for _ in range(reps):
            torch.bmm(a, b)
        best = max(best, 2 * members * m * k * n * reps / (cpu_time() - t) / 1e9)
    return best


def population_members(count: int, offset: int = 0) -> list[DQNMember]:
    """Grid-like membranes (so members differ), one seed each."""
    grid = [(a, b, th) for a in (0.25, 0.5, 0.75) for b in (0.25, 0.5, 0.75) for th in (0.1, 0.2, 0.5)]
    return [DQNMember(Membrane(*grid[(offset + i) % len(grid)]), seed=1000 + offset + i) for i in range(count)]


@dataclass
class Row:
    variant: str
    members: int
    sim_time: int
    steps: int
    loop_s: float  # wall clock
    loop_cpu_s: float  # process CPU time (all rates below are per CPU second)
    env_steps_per_s: float
    member_updates_per_s: float
    update_ms: float
    update_gflops: float
    peak_gflops: float
    compile_s: float
    speedup_vs_one_by_one: float | None = None
    # hidden spikes per neuron per simulation step over the timed steps' action selections: the
    # native update's work grows with it, the dense products' does not
    firing_rate: float | None = None


def measure(variant: str, members: list[DQNMember], sim_time: int, steps: int, update_reps: int,
            peak: float, chunk: int) -> Row:
    dtype, compiled, native = VARIANTS[variant]
    settings = DQNSettings(episodes=10**9, sim_time=sim_time, matmul_dtype=dtype, compile=compiled, member_chunk=chunk,
                           native_update=native)
    pop = DQNPopulation(settings, members)
    assert (pop.backends.update.name == "native") == native, f"{variant}: the native update did not build here"
    t = time.perf_counter()
    while pop.updates[0] < 3:  # replay past one batch (the published start condition), first updates compiled
        pop.step()
    warm, warm_steps = time.perf_counter() - t, pop.step_count
    start_updates = int(pop.updates[0])
    start_spikes = float(pop.spike_totals.sum())
    t, c = time.perf_counter(), cpu_time()
    for _ in range(steps):
        pop.step()
    loop, loop_cpu = time.perf_counter() - t, cpu_time() - c
    assert pop.work.rows.size == len(members), "a member left the population during the benchmark"
    n_updates = int(pop.updates[0]) - start_updates
    batch = pop.replay.sample(BATCH, pop.work.rows)
    c = cpu_time()
    for _ in range(update_reps):
        pop.work.update(batch)
    update_s = (cpu_time() - c) / update_reps
    P = len(members)
    return Row(
        variant=variant, members=P, sim_time=sim_time, steps=steps, loop_s=loop, loop_cpu_s=loop_cpu,
        env_steps_per_s=P * steps / loop_cpu, member_updates_per_s=P * n_updates / loop_cpu,
        update_ms=update_s * 1e3, update_gflops=P * update_flops(sim_time) / update_s / 1e9, peak_gflops=peak,
        compile_s=max(0.0, warm - loop / steps * warm_steps) if pop.work.compiled else 0.0,
        firing_rate=(float(pop.spike_totals.sum()) - start_spikes) / (P * steps * sum(HIDDEN) * sim_time),
    )


def project(rows: list[Row], solo_rates: dict[tuple[str, int], float], variant: str, chunk: int,
            workers: int) -> dict | None:
    """The paper grid's projected wall time at `variant`'s steady-state rates (module docstring);
    `solo_rates`: the one-by-one env-steps/s per (variant, T)."""
    full = {r.sim_time: r for r in rows if r.variant == variant and r.members == PAPER_MEMBERS}
    if not full:
        return None
    times = sorted(full)
    member_step_s = [1.0 / full[t].env_steps_per_s for t in times]  # CPU s per member-step at P = 121
    width = chunk or PAPER_MEMBERS
    solo_share = {t: (1.0 / solo_rates[(variant, t)]) / (width * member_step_s[i]) for i, t in enumerate(times)}
    runs = [p for p in FULL_SIZE_RUNS if p.exists()]
    steps, emulator, source = paper_steps(runs)
    inflation = tail_inflation(runs, width, solo_share) if runs else {k: 1.0 for k in steps}
    compile_s = float(np.mean([full[t].compile_s for t in times]))
    pops = {}
    for t in TIMES:
        for e in ENCODINGS:
            train = PAPER_MEMBERS * steps[(t, e)] * float(np.interp(t, times, member_step_s)) * inflation[(t, e)]
            pops[f"T{t}-{e}"] = train + compile_s + (emulator or {}).get((t, e), 0.0)
    wall = longest_first(list(pops.values()), workers)
    # the floor of a design that does the dense products: their work alone, at the bmm peak measured at its shapes
    peak = full[times[0]].peak_gflops * 1e9
    floor = longest_first([PAPER_MEMBERS * steps[(t, e)] / DQNSettings.learn_every * update_flops(t) / peak
                           for t in TIMES for e in ENCODINGS], workers)
    print(f"projected paper grid at {variant}'s steady-state rates (measured at T = {times}, chunk {width}, "
          f"{workers} workers; env-steps per member: {source}; tail inflation "
          f"{min(inflation.values()):.2f}-{max(inflation.values()):.2f}): {wall / 3600:.2f} h; "
          f"its matmul work alone at the bmm peak ({peak / 1e9:.0f} GFLOP/s): {floor / 3600:.2f} h", flush=True)
    return {"variant": variant, "projected_paper_grid_s": wall, "matmul_floor_s": floor, "population_s": pops,
            "tail_inflation": {f"T{t}-{e}": v for (t, e), v in inflation.items()}, "solo_share": solo_share,
            "paper_steps_source": source}


def project_variants(rows: list[Row], solo_rates: dict[tuple[str, int], float], variants: list[str],
                     args: argparse.Namespace) -> list[dict]:
    """`project` for each variant that measured P = 121."""
    return [p for v in variants for p in [project(rows, solo_rates, v, args.chunk, args.workers)] if p]


def fastest_rows(rows: list[Row]) -> list[Row]:
    """One row per (variant, P, T): the fastest of the runs. Noise between processes here only slows a
    run (10-40% from one process to the next), so the best run is the closest to the machine's rate."""
    best: dict[tuple[str, int, int], Row] = {}
    for r in rows:
        key = (r.variant, r.members, r.sim_time)
        if key not in best or r.env_steps_per_s > best[key].env_steps_per_s:
            best[key] = r
    return list(best.values())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="1,11,121", help="population sizes, comma-separated")
    ap.add_argument("--times", default="3,5,10", help="simulation times, comma-separated")
    ap.add_argument("--variants", default=",".join(VARIANTS), help=f"of {', '.join(VARIANTS)}")
    ap.add_argument("--steps", type=int, default=200, help="timed environment steps per measurement")
    ap.add_argument("--update-reps", type=int, default=10, help="timed updates per measurement")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (1: as the published code runs)")
    ap.add_argument("--chunk", type=int, default=DQNSettings.member_chunk,
                    help="members per update call (DQNSettings.member_chunk; 0: the whole population at once)")
    ap.add_argument("--json", help="also write the rows to this file")
    ap.add_argument("--project", action=argparse.BooleanOptionalAction, default=True,
                    help="also print the paper grid's projected wall time at these rates (when P = 121 is measured)")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="cores the projection schedules on")
    ap.add_argument("--from-json", metavar="FILE", nargs="+",
                    help="measure nothing: project from the rows earlier --json runs wrote (with --project); "
                         "with several files, each (variant, P, T) row from the run where it was fastest")
    args = ap.parse_args()
    if args.from_json:
        rows = fastest_rows([Row(**r) for f in args.from_json for r in json.loads(Path(f).read_text())["rows"]])
        solo = {(r.variant, r.sim_time): r.env_steps_per_s / r.speedup_vs_one_by_one for r in rows}
        projections = project_variants(rows, solo, list(dict.fromkeys(r.variant for r in rows)), args)
        if args.json:
            Path(args.json).write_text(json.dumps({"from": args.from_json, "projections": projections}, indent=2, default=float))
        return
    torch.set_num_threads(args.threads)
    sizes = [int(x) for x in args.sizes.split(",")]
    times = [int(x) for x in args.times.split(",")]
    variants = args.variants.split(",")
    for v in variants:
        if v not in VARIANTS:
            sys.exit(f"unknown variant {v!r}; expected one of {', '.join(VARIANTS)}")
    torch.manual_seed(0)
    rows: list[Row] = []
    solo_rates: dict[tuple[str, int], float] = {}
    peaks = {(P, dt): bmm_peak(P, dt, 30) for P in sorted({1, *sizes}) for dt in (torch.float32, torch.bfloat16)}
    for variant in variants:
        dtype = torch.bfloat16 if VARIANTS[variant][0] == "bfloat16" else torch.float32
        for T in times:
            # the one-by-one baseline: P = 1 populations, two different members, same run
            solo = [measure(variant, population_members(1, offset=k), T, args.steps, args.update_reps,
                            peaks[(1, dtype)], args.chunk) for k in (0, 13)]
            solo_rate = solo_rates[(variant, T)] = float(np.mean([r.env_steps_per_s for r in solo]))
            for P in sizes:
                row = solo[0] if P == 1 else measure(variant, population_members(P), T, args.steps,
                                                     args.update_reps, peaks[(P, dtype)], args.chunk)
                row.speedup_vs_one_by_one = row.env_steps_per_s / solo_rate
                rows.append(row)
                print(f"{variant:13s} P={P:4d} T={T:2d}  {row.env_steps_per_s:9.0f} env-steps/s "
                      f"{row.member_updates_per_s:8.0f} member-updates/s  x{row.speedup_vs_one_by_one:5.1f} "
                      f"vs one-by-one  update {row.update_ms:7.2f} ms = {row.update_gflops:6.1f} GFLOP/s "
                      f"({100 * row.update_gflops / row.peak_gflops:4.1f}% of bmm peak {row.peak_gflops:.0f})"
                      + f"  firing {row.firing_rate:.2f}"
                      + (f"  compile {row.compile_s:.0f} s" if row.compile_s else ""), flush=True)
    machine = {"cpu": cpu_model(), "cores": os.cpu_count(),
               "torch": torch.__version__, "threads": torch.get_num_threads(), "argv": sys.argv[1:],
               "loadavg_end": os.getloadavg()}
    projections = project_variants(rows, solo_rates, variants, args) if args.project else []
    print(json.dumps(machine))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"machine": machine, "peaks": {f"{P}-{dt}": v for (P, dt), v in peaks.items()},
                       "rows": [asdict(r) for r in rows], "projections": projections}, fh, indent=2, default=float)


if __name__ == "__main__":
    main()
