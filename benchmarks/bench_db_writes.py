"""How many trial results per second the driver's single writer can record (docs/SCALING.md).

Runs the real results layer (snnsweep.results: SQLAlchemy engine with WAL, busy timeout and
foreign keys; `store.record_results`, which writes each checkpoint file atomically with fsync and
then the population's rows in one transaction) on the real trial rows of a sweep spec, with
result payloads of the real size: a 1,000-episode learning curve, two firing rates, and a checkpoint
of the size the agents write (DQN Q-network ~23 KB; TD3 actor ~0.5 MB). Each scenario gets a
fresh database. What it measures is the driver's bookkeeping only: no training, no Ray.

    .venv/bin/python benchmarks/bench_db_writes.py                 # SQLite in a temp dir
    .venv/bin/python benchmarks/bench_db_writes.py --db postgresql+psycopg://u:p@host/db
    .venv/bin/python benchmarks/bench_db_writes.py --json out.json
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from snnsweep.agents.common import state_dict_bytes
from snnsweep.results import store
from snnsweep.results.engine import connect
from snnsweep.results.store import TrialRecord
from snnsweep.spec import find_spec, load_spec
from snnsweep.sweep.driver import prepare

EPISODES = 1000  # the paper's CartPole budget: one return per episode in every learning curve


@dataclass
class Scenario:
    name: str
    study: str  # sweep spec (kind, study) whose real trial rows are recorded
    kind: str
    batch: int  # records per transaction: the population size the driver records at once
    checkpoint: str  # "dqn" | "td3" | "none"
    rows: int  # results recorded (sweeps of the spec are repeated to get this many rows)


@dataclass
class Result:
    name: str
    batch: int
    checkpoint_kb: float
    rows: int
    seconds: float
    rows_per_s: float
    rows_per_cpu_s: float  # rows per second of this process's CPU time: what a machine to itself would get
    tx_ms_median: float
    tx_ms_p95: float
    create_rows_per_s: float  # the sweep's pending rows, written once at the start


SCENARIOS = [
    Scenario("cartpole, population 121", "cartpole", "grid", 121, "dqn", 1936),
    Scenario("cartpole, population 18 (quick)", "cartpole", "grid", 18, "dqn", 1936),
    Scenario("cartpole, one row per transaction", "cartpole", "grid", 1, "dqn", 600),
    Scenario("cartpole, population 121, no checkpoint", "cartpole", "grid", 121, "none", 1936),
    Scenario("td3 hopper, population 5", "hopper", "td3", 5, "td3", 300),
]


def checkpoint_bytes(kind: str) -> bytes | None:
    """A plain state dict of the shapes the agents save (the layer sizes of ARCHITECTURE.md)."""
    g = torch.Generator().manual_seed(0)
    if kind == "dqn":  # two-neuron CartPole input (8), hidden 64, 64, two actions, plus membrane buffers
        shapes = {"w0": (8, 64), "w1": (64, 64), "w2": (64, 2)}
        shapes |= {f"{p}_{layer}": (1, 64) for p in ("alpha", "beta", "theta") for layer in (1, 2)}
    elif kind == "td3":  # Hopper actor: 11 observations, hidden 400, 300, three actions
        shapes = {"w0": (11, 400), "w1": (400, 300), "w2": (300, 3), "obs_max": (1, 11)}
        shapes |= {f"{p}_{layer}": (1, n) for p in ("alpha", "beta", "theta") for layer, n in ((1, 400), (2, 300))}
    else:
        return None
    return state_dict_bytes({k: torch.randn(*s, generator=g) for k, s in shapes.items()})


def make_records(trial_ids: list[int], ckpt: bytes | None, rng: np.random.Generator) -> list[TrialRecord]:
    out = []
    for tid in trial_ids:
        returns = rng.integers(8, 201, EPISODES).astype(float).tolist()
        out.append(TrialRecord(
            trial_id=tid, status="completed", error=None, host="bench/127.0.0.1", wall_time_s=123.4,
            env_steps=int(sum(returns)), returns=returns, metric=float(np.mean(returns[-100:])), solved=False,
            episodes_to_solve=None, firing_rates=[float(rng.random()), float(rng.random())],
            extra={"best_checkpoint_episode": 900}, checkpoint=ckpt,
        ))
    return out


def run_scenario(sc: Scenario, db_url: str, storage: Path, seed: int = 0) -> Result:
    engine = connect(db_url)
    spec = load_spec(find_spec(sc.study, sc.kind), preset="paper")
    ckpt = checkpoint_bytes(sc.checkpoint)
    rng = np.random.default_rng(seed)
    batches: list[list[int]] = []
    created, create_s = 0, 0.0
    sweep_ids: list[int] = []
    n = 0
    while created < sc.rows:  # repeat the spec under new sweep names until there are enough rows
        name = f"bench-{os.getpid()}-{len(sweep_ids)}-{sc.batch}-{sc.checkpoint}"
        t0 = time.perf_counter()
        sweep_id, _, _ = prepare(engine, spec, name=name)
        create_s += time.perf_counter() - t0
        sweep_ids.append(sweep_id)
        ids = list(store.todo_trials(engine, sweep_id).values())[: sc.rows - created]
        created += len(ids)
        batches.extend([(sweep_id, ids[i : i + sc.batch]) for i in range(0, len(ids), sc.batch)])
    tx_ms: list[float] = []
    total = cpu = 0.0
    for sweep_id, ids in batches:
        records = make_records(ids, ckpt, rng)  # built outside the timer: the workers send them ready-made
        t0, c0 = time.perf_counter(), time.process_time()
        store.record_results(engine, sweep_id, records, storage / f"s{sweep_id}")
        dt = time.perf_counter() - t0
        cpu += time.process_time() - c0
        total += dt
        tx_ms.append(dt * 1e3)
        n += len(ids)
    engine.dispose()
    q = statistics.quantiles(tx_ms, n=20) if len(tx_ms) >= 2 else tx_ms * 19
    return Result(
        name=sc.name, batch=sc.batch, checkpoint_kb=round(len(ckpt or b"") / 1024, 1), rows=n,
        seconds=round(total, 3), rows_per_s=round(n / total, 1),
        rows_per_cpu_s=round(n / cpu, 1), tx_ms_median=round(statistics.median(tx_ms), 2),
        tx_ms_p95=round(q[18], 2), create_rows_per_s=round(created / create_s, 1),
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--db", help="SQLAlchemy URL (default: a fresh SQLite file per scenario in a temp dir)")
    ap.add_argument("--dir", help="where the SQLite files and checkpoints go (default: a temp dir, removed after)")
    ap.add_argument("--only", help="run the scenarios whose name contains this text")
    ap.add_argument("--json", help="also write the results as JSON here")
    args = ap.parse_args(argv)
    scenarios = [s for s in SCENARIOS if not args.only or args.only in s.name]
    results = []
    print(f"load average (1 min) at start: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs", flush=True)
    with tempfile.TemporaryDirectory(prefix="snnsweep-bench-db-", dir=args.dir) as tmp:
        for i, sc in enumerate(scenarios):
            url = args.db or f"sqlite:///{Path(tmp) / f'bench{i}.db'}"
            results.append(run_scenario(sc, url, Path(tmp) / f"ckpt{i}"))
            r = results[-1]
            print(f"{r.name:44s} batch {r.batch:4d}  ckpt {r.checkpoint_kb:6.1f} KB  {r.rows:5d} rows  "
                  f"{r.rows_per_s:8.1f} rows/s ({r.rows_per_cpu_s:.0f} per CPU s)  tx median {r.tx_ms_median:8.2f} ms  p95 {r.tx_ms_p95:8.2f} ms  "
                  f"(create {r.create_rows_per_s:.0f} rows/s)", flush=True)
    if args.json:
        meta = {"python": platform.python_version(), "machine": platform.machine(), "cpus": os.cpu_count(),
                "db": args.db or "sqlite (temp file)", "argv": sys.argv[1:],
                "loadavg_1m": os.getloadavg()[0]}
        Path(args.json).write_text(json.dumps({"meta": meta, "results": [asdict(r) for r in results]}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
