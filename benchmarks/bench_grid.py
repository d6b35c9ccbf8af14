"""End to end: the real `snnsweep grid` path on a slice with every shape of the paper's CartPole grid,
and the projected wall time of the whole paper grid on this machine.

It writes a spec with the paper grid's 16 populations (simulation time 3..10 x one-/two-neuron
encoding) on a smaller alpha = beta x threshold plane and fewer episodes, runs it through the CLI
exactly as a user does (spec -> embedded Ray on all cores -> SQLite -> checkpoints -> dashboards),
samples the machine's CPU utilisation while it runs, and reads back from the results database:
wall time, env-steps, compile time, emulator scoring time and per-population times.

The projection: every paper population is 121 members. From when the slice population's members
finished (they step together, so the k-th finished at global step s_k with w_k members left
before it) a fit gives what one step costs: a + b * w seconds with w members. A paper population
then takes its compile time, plus a x (its longest member's env-steps at 1,000 episodes), plus
b x (its 121 members' env-steps), plus its emulator scoring; the 16 populations are scheduled
longest first on the machine's cores, as the driver does. (The older figure, each population at
its slice's average env-steps/s, is printed beside it: that average carries the slice's own tail.) Env-steps
per member at 1,000 episodes come from a finished full-size run when one is given (`--paper-steps`: an export such as
docs/reproduction/cartpole-grid-reproduce.csv.gz, or a CSV with sim_time, encoding, env_steps), else
by default from the reproduction's exports in docs/reproduction/, else from the
constant below; simulation times without data are interpolated linearly.

    .venv/bin/python benchmarks/bench_grid.py                       # plane 11 x 11, 100 episodes
    .venv/bin/python benchmarks/bench_grid.py --plane 4 --episodes 20 --json out.json
    .venv/bin/python benchmarks/bench_grid.py --paper-steps docs/reproduction/cartpole-grid-reproduce.csv.gz \
        docs/reproduction/cartpole-grid-reproduce-long.csv.gz   # both halves of the full-size run
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pandas as pd
from projection import (  # benchmarks/projection.py: run as a script, its folder is on sys.path
    ENCODINGS,
    FULL_SIZE_RUNS,
    PAPER_MEMBERS,
    REPO,
    TIMES,
    longest_first,
    paper_longest,
    paper_steps,
    population_emulator_s,
    step_cost,
)

from snnsweep.agents.hardware import cpu_model


def spec_text(plane: int, episodes: int, compile_mode: str, native: bool = True) -> str:
    values = [round(float(v), 3) for v in np.linspace(0.0, 1.0, plane)] if plane > 1 else [0.5]
    compile_value = {"auto": '"auto"', "on": "true", "off": "false"}[compile_mode]
    return f"""
[sweep]
name = "bench-grid"
kind = "grid"
algorithm = "dqn"
description = "bench_grid.py: every (T, encoding) shape of the paper grid, {plane} x {plane} plane"
default_preset = "bench"

[agent]
env_id = "CartPole-v0"
episodes = {episodes}
truncation_as_terminal = true
native_update = {str(native).lower()}

[grid]
alpha = {values}
beta = "alpha"
threshold = {values}
sim_time = {TIMES}
encoding = {json.dumps(ENCODINGS)}
timing = ["reference"]
seed = [0]
sigma = [0.0]

[execution]
population_size = 121
compile = {compile_value}

[presets.bench]
"""


class CpuSampler:
    """The machine's CPU utilisation (all cores, from /proc/stat) once a second while a run goes on."""

    def __init__(self) -> None:
        self.samples: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    @staticmethod
    def _read() -> tuple[int, int]:
        fields = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
        idle = fields[3] + fields[4]
        return sum(fields), idle

    def _run(self) -> None:
        total, idle = self._read()
        while not self._stop.wait(1.0):
            t2, i2 = self._read()
            if t2 > total:
                self.samples.append(1.0 - (i2 - idle) / (t2 - total))
            total, idle = t2, i2

    def __enter__(self) -> CpuSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--plane", type=int, default=11, help="alpha = beta and threshold values each (11: the paper's)")
    # 100: with the native kernels a 30-episode population lasts seconds, most of it before the
    # replay holds a batch (no updates), so its rate overstated the steady state's (docs/BENCHMARKS.md)
    ap.add_argument("--episodes", type=int, default=100, help="episodes per trial")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="populations at once (default: all cores)")
    ap.add_argument("--compile", dest="compile_mode", choices=["auto", "on", "off"], default="auto")
    ap.add_argument("--native", action=argparse.BooleanOptionalAction, default=True,
                    help="the native DQN update (the default path); --no-native: the torch path's update")
    ap.add_argument("--emulator-episodes", type=int, default=None, help="override execution.emulator_episodes")
    ap.add_argument("--paper-steps", nargs="+", metavar="FILE", default=[str(p) for p in FULL_SIZE_RUNS if p.exists()],
                    help="exports (or CSVs with sim_time, encoding, env_steps) of finished full-size runs, joined "
                         "(default: the reproduction's, in docs/reproduction/)")
    ap.add_argument("--keep", help="keep the run's folder here instead of a temporary one")
    ap.add_argument("--json", help="also write the measurements to this file")
    args = ap.parse_args()

    folder = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench-grid-"))
    folder.mkdir(parents=True, exist_ok=True)
    spec = folder / "bench-grid.toml"
    text = spec_text(args.plane, args.episodes, args.compile_mode, args.native)
    if args.emulator_episodes is not None:
        text = text.replace("compile =", f"emulator_episodes = {args.emulator_episodes}\ncompile =", 1)
    spec.write_text(text)
    db = folder / "bench.db"
    cmd = [str(Path(sys.executable).parent / "snnsweep"), "grid", str(spec), "--db", str(db), "--storage",
           str(folder / "storage"), "--dashboards", str(folder / "dashboards"), "--workers", str(args.workers)]
    load_start = os.getloadavg()
    start = time.perf_counter()
    with CpuSampler() as cpu:
        proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        sys.exit(f"snnsweep grid failed ({proc.returncode}):\n{proc.stderr[-3000:]}")

    from snnsweep.results import load_trials

    trials = load_trials(f"sqlite:///{db}", "bench-grid")
    done = trials[trials["status"] == "completed"]
    extra = pd.DataFrame(list(done["extra"]), index=done.index)
    done = done.assign(compile_s=extra.get("compile_s"), compiled=extra.get("compiled"),
                       emulator_s=population_emulator_s(done["emulator"]))
    pops = []
    for (t, e), g in done.groupby(["sim_time", "encoding"]):
        pop_wall = float(g["wall_time_s"].max())  # members report their time at their own end
        step_s, member_step_s = step_cost(g["env_steps"].to_numpy(), g["wall_time_s"].to_numpy())
        pops.append({
            "sim_time": int(t), "encoding": e, "members": len(g), "wall_s": pop_wall,
            "env_steps": int(g["env_steps"].sum()), "env_steps_per_s": float(g["env_steps"].sum()) / pop_wall,
            "step_ms": 1e3 * step_s, "member_step_us": 1e6 * member_step_s,
            "compile_s": float(g["compile_s"].max()) if g["compile_s"].notna().any() else 0.0,
            "emulator_s": float(g["emulator_s"].max()) if g["emulator_s"].notna().any() else 0.0,
            "compiled": bool(g["compiled"].all()) if g["compiled"].notna().all() else None,
        })
    pops_df = pd.DataFrame(pops).sort_values(["sim_time", "encoding"])
    steps, paper_emulator, steps_source = paper_steps(args.paper_steps)
    # env-steps/s while training, without the compile time spent inside the population's wall time
    train_rate = {(r.sim_time, r.encoding): r.env_steps / max(1e-9, r.wall_s - r.compile_s) for r in pops_df.itertuples()}
    # a population's env-steps/s at 121 members is what --plane 11 measures; smaller planes understate it
    # plus its emulator scoring: as the full-size run measured it (models trained 1,000 episodes play longer
    # episodes than the slice's), else the slice's own time, which then understates it
    emulator_at = paper_emulator or {(r.sim_time, r.encoding): r.emulator_s for r in pops_df.itertuples()}
    # the projection: a paper population's steps at the cost the slice's population measured per step
    # and per member (step_cost), its working set shrinking as the full-size run's members finished:
    # a global step for every step of its longest member, and a member-step for each member's own.
    # A slice's average rate would carry the slice's own tail, which at 100 episodes is far heavier
    # than at 1,000 (its members' step counts differ by more, relative to their length).
    longest = paper_longest(args.paper_steps, steps)
    paper_pop_s = [r.compile_s + 1e-3 * r.step_ms * longest[(r.sim_time, r.encoding)]
                   + 1e-6 * r.member_step_us * PAPER_MEMBERS * steps[(r.sim_time, r.encoding)]
                   + emulator_at[(r.sim_time, r.encoding)] for r in pops_df.itertuples()]
    at_slice_rate = longest_first([r.compile_s + PAPER_MEMBERS * steps[(r.sim_time, r.encoding)] / train_rate[(r.sim_time, r.encoding)]
                                   + emulator_at[(r.sim_time, r.encoding)] for r in pops_df.itertuples()], args.workers)
    projected_emulator = sum(emulator_at[(r.sim_time, r.encoding)] for r in pops_df.itertuples())
    projected = longest_first(paper_pop_s, args.workers)
    emulator_total = float(pops_df["emulator_s"].sum())
    result = {
        "machine": {"cpu": cpu_model(), "cores": os.cpu_count(),
                    "python": platform.python_version(), "loadavg_start": load_start, "loadavg_end": os.getloadavg()},
        "command": " ".join(["benchmarks/bench_grid.py", *sys.argv[1:]]),
        "plane": args.plane, "episodes": args.episodes, "workers": args.workers, "compile": args.compile_mode, "native": args.native,
        "wall_s": wall, "trials": len(trials), "completed": len(done), "env_steps": int(done["env_steps"].sum()),
        "env_steps_per_s": float(done["env_steps"].sum()) / wall,
        "cpu_utilisation_mean": float(np.mean(cpu.samples)) if cpu.samples else None,
        "cpu_utilisation_p10": float(np.percentile(cpu.samples, 10)) if cpu.samples else None,
        "compile_s_total": float(pops_df["compile_s"].sum()), "emulator_s_total": emulator_total,
        "env_steps_per_trial": {"min": int(done["env_steps"].min()), "median": float(done["env_steps"].median()),
                                "max": int(done["env_steps"].max())},
        "paper_steps_source": steps_source, "projected_paper_grid_s": projected,
        "projected_at_slice_rate_s": at_slice_rate,
        "projected_emulator_s": projected_emulator, "projected_emulator_share": projected_emulator / sum(paper_pop_s),
        "populations": pops_df.to_dict(orient="records"),
    }
    print(pops_df.to_string(index=False, float_format=lambda v: f"{v:,.1f}"))
    print(f"\nslice: {len(done)}/{len(trials)} trials, {result['env_steps']:,} env-steps in {wall:,.0f} s wall "
          f"({result['env_steps_per_s']:,.0f} env-steps/s), compile {result['compile_s_total']:,.0f} s and emulator "
          f"{emulator_total:,.0f} s summed over populations; CPU utilisation mean "
          f"{100 * (result['cpu_utilisation_mean'] or 0):.0f}% (10th percentile {100 * (result['cpu_utilisation_p10'] or 0):.0f}%) "
          f"of {os.cpu_count()} cores; load average {load_start[0]:.2f} at start")
    print(f"projected paper grid (1,936 trials, 16 populations of {PAPER_MEMBERS}, env-steps per member: {steps_source}, "
          f"longest first on {args.workers} workers, each population at the cost per step and per member-step "
          f"fitted to its members' finishes, step_ms + member_step_us above): "
          f"{projected / 3600:.2f} h, of which emulator scoring {100 * result['projected_emulator_share']:.1f}% of the "
          f"populations' time ({'as the full-size run measured it' if paper_emulator else 'the slice’s own, an underestimate'}); "
          f"at each population's average env-steps/s instead (its own shorter tail included): {at_slice_rate / 3600:.2f} h")
    if args.plane < 11:
        print(f"(a {args.plane * args.plane}-member population is slower per member than the paper's 121: "
              "only --plane 11 measures the rate the projection needs)")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2, default=float))


if __name__ == "__main__":
    main()
