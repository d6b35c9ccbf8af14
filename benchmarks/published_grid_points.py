"""The published code's own DQN on grid points of the paper's membrane plane, recorded as snnsweep results.

The paper's Table 1 gives, per simulation time and encoding, the share of its alpha = beta x threshold
plane that solves CartPole-v0. Where snnsweep's share differs, this tells "snnsweep trains differently
from the published code" apart from "the table differs from what its own code gives": it trains the
published CartPole notebook's spiking DQN unchanged (its `Agent` and `DSNN`, its hyperparameter cells,
its first training seed) on a list of points and stores each in a results database as a sweep, in the
format of `snnsweep export` (metric: the best 100-episode average, as snnsweep computes it; the
published code's own figure, which also averages the first 99 partial windows, in `extra`).

It needs a local copy of the published code (github.com/mahmoudakl/dsrl; nothing is downloaded, nothing
of it is copied here) and runs it in this environment (torch, gymnasium): the copy's `src/` is imported
as it is. Each point trains in its own process, one torch thread, `--workers` at a time:

    .venv/bin/python benchmarks/published_grid_points.py train --code ~/dsrl --sim-time 5 \\
        --encoding two-neuron --sample 40 --workers 2 --db storage/published.db \\
        --export docs/reproduction/published-dsrl-T5-two-neuron.csv.gz
    .venv/bin/python benchmarks/published_grid_points.py compare \\
        --ours docs/reproduction/cartpole-grid-reproduce-fine.csv.gz \\
        --theirs docs/reproduction/published-dsrl-T5-two-neuron.csv.gz

`train` is resumable: run it again with the same arguments and it trains only the points that have no
result yet (Ctrl-C loses at most the points in training). With `--export`, the export is rewritten after
every point, and the points it holds are not trained again even in a new database: the run continues on
another machine from the committed export alone. `--points "0.5,0.2;0.3,0.45"` names
(alpha, threshold) pairs instead of a random sample of the 0.05-step plane.
"""
from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import json
import multiprocessing
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

NOTEBOOK = Path("CartPole-v0") / "training_q_learning.ipynb"
SOURCES = ("src/dqn_agent.py", "src/model.py", str(NOTEBOOK), "seeds/training_seeds.npy")
PLANE = [round(0.05 * k, 2) for k in range(21)]  # alpha = beta and threshold over [0, 1] in steps of 0.05
REWARD_THRESHOLD = 195.0  # CartPole-v0's: solved when the 100-episode average reaches it
ENV_ID = "CartPole-v0"


# -- the published code --------------------------------------------------------------------------


def check_copy(code: Path) -> None:
    missing = [s for s in SOURCES if not (code / s).is_file()]
    if missing:
        raise SystemExit(f"error: {code} is not a copy of the published code (missing {', '.join(missing)})")


def code_revision(code: Path) -> str:
    """The copy's git commit, or (no .git) a hash of the files this script uses."""
    try:
        out = subprocess.run(["git", "-C", str(code), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
        if out.returncode == 0:
            return out.stdout.strip()
    except OSError:
        pass
    digest = hashlib.sha256()
    for s in SOURCES:
        digest.update((code / s).read_bytes())
    return "sha256:" + digest.hexdigest()


def notebook_settings(code: Path) -> dict[str, Any]:
    """The notebook's environment and hyperparameter cells, executed as written (its values, not ours)."""
    import torch

    cells = json.loads((code / NOTEBOOK).read_text())["cells"]
    values: dict[str, Any] = {"torch": torch}
    wanted = ("# Environment specific parameters", "# Hyperparameters")
    for cell in cells:
        source = "".join(cell.get("source", []))
        if cell.get("cell_type") == "code" and source.lstrip().startswith(wanted):
            exec(source, values)  # noqa: S102  (the notebook's own assignments, from the user's local copy)
    names = ("max_steps", "batch_size", "discount_factor", "eps_start", "eps_end", "eps_decay", "update_every",
             "target_update_frequency", "learning_rate", "replay_memory_size", "tau")
    missing = [n for n in names if n not in values]
    if missing:
        raise SystemExit(f"error: the notebook {code / NOTEBOOK} does not set {', '.join(missing)}")
    return {n: values[n] for n in names}


def train_point(code: str, alpha: float, threshold: float, sim_time: int, encoding: str, episodes: int,
                seed_index: int) -> dict[str, Any]:
    """One point with the published Agent and DSNN, in this (fresh) process: its returns and its own figures."""
    import torch
    import torch.optim as optim

    torch.set_num_threads(1)
    sys.path.insert(0, str(Path(code) / "src"))
    from dqn_agent import Agent  # the published code, imported from the user's copy
    from model import DSNN

    h = notebook_settings(Path(code))
    seed = int(np.load(Path(code) / "seeds" / "training_seeds.npy")[seed_index])
    architecture = [8 if encoding == "two-neuron" else 4, 64, 64, 2]
    torch.manual_seed(seed)  # as the notebook's training cell does, before building the networks
    random.seed(seed)
    nets = [DSNN(architecture, seed, alpha, alpha, 1, h["batch_size"], threshold, sim_time, h["learning_rate"])
            for _ in range(2)]  # weight_scale 1, as the notebook's SNN cell
    policy, target = nets
    target.load_state_dict(policy.state_dict())
    optimizer = optim.Adam(policy.parameters(), lr=h["learning_rate"])
    started = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="published-dqn-") as result_dir:  # where it saves its best checkpoint
        agent = Agent(ENV_ID, policy, target, architecture, h["batch_size"], h["replay_memory_size"],
                      h["discount_factor"], h["eps_start"], h["eps_end"], h["eps_decay"], h["update_every"],
                      h["target_update_frequency"], optimizer, h["learning_rate"], episodes, h["max_steps"], 0,
                      result_dir, seed, h["tau"], spiking=True, two_neuron=encoding == "two-neuron")
        with contextlib.redirect_stdout(io.StringIO()):  # its per-episode progress line
            _, scores, best_average, best_after = agent.train_agent()
    return {"returns": [float(s) for s in scores], "best_average": float(best_average),
            "best_after": int(best_after), "wall_time_s": time.monotonic() - started, "seed": seed}


# -- the results database ------------------------------------------------------------------------


def grid_points(args: argparse.Namespace) -> list[tuple[float, float]]:
    if args.points:
        try:
            pairs = [tuple(float(v) for v in p.split(",")) for p in args.points.split(";") if p.strip()]
        except ValueError:
            raise SystemExit(f"error: --points {args.points!r}: expected 'alpha,threshold;alpha,threshold;...'") from None
        if not pairs or any(len(p) != 2 or not all(0.0 <= v <= 1.0 for v in p) for p in pairs):
            raise SystemExit(f"error: --points {args.points!r}: pairs of numbers in [0, 1] expected")
        return [(round(a, 4), round(t, 4)) for a, t in pairs]
    plane = [(a, t) for a in PLANE for t in PLANE]
    if not 1 <= args.sample <= len(plane):
        raise SystemExit(f"error: --sample {args.sample} is out of range (1 to {len(plane)})")
    rng = np.random.default_rng(args.sample_seed)
    return sorted(plane[i] for i in rng.choice(len(plane), size=args.sample, replace=False))


def trial_row(index: int, alpha: float, threshold: float, args: argparse.Namespace) -> dict[str, Any]:
    key = (f"variant=snn,network=snn,seed=0,alpha={alpha},beta={alpha},threshold={threshold},sigma=0.0,"
           f"sim_time={args.sim_time},encoding={args.encoding},timing=reference")
    return dict(index=index, key=key, population="published", algorithm="dqn", env_id=ENV_ID, variant="snn",
                network="snn", alpha=alpha, beta=alpha, threshold=threshold, sigma=0.0, sim_time=args.sim_time,
                encoding=args.encoding, timing="reference", seed=0, budget=args.episodes, budget_unit="episodes",
                settings={"published_code": True})


def train(args: argparse.Namespace) -> int:
    from snnsweep.agents.common import paper_metrics
    from snnsweep.results import connect, export_sweep, load_trials, store

    code = Path(args.code).expanduser().resolve()
    check_copy(code)
    points = grid_points(args)
    revision = code_revision(code)
    spec = {"code_revision": revision, "settings": notebook_settings(code), "episodes": args.episodes,
            "sim_time": args.sim_time, "encoding": args.encoding, "seed_index": args.seed_index,
            "points": [list(p) for p in points]}
    spec_json = json.loads(json.dumps(spec, default=str))
    spec_hash = hashlib.sha256(json.dumps(spec_json, sort_keys=True).encode()).hexdigest()
    name = args.name or f"published-dsrl-T{args.sim_time}-{args.encoding}"
    engine = connect(args.db)
    try:
        sweep_id = store.create_or_verify_sweep(
            engine, name=name, kind="grid", algorithm="dqn", preset="published-code", spec_path=str(code / NOTEBOOK),
            spec_toml="", spec_json=spec_json, spec_hash=spec_hash,
            trials=[trial_row(i, a, t, args) for i, (a, t) in enumerate(points)])
        checkpoints = Path(args.db).parent / "checkpoints" / name  # none are written: the points keep no model
        restored = restore_from_export(engine, sweep_id, name, args.export, checkpoints)
        trials = load_trials(engine, name)
        todo = trials[trials["status"] != "completed"]
        # in a random order: a run stopped part-way then holds a random subset of the sample, not its low-alpha end
        todo = todo.sample(frac=1.0, random_state=args.sample_seed)
        if restored:
            print(f"{restored} points restored from {args.export}", flush=True)
        print(f"{name}: {len(points)} points, {len(todo)} to train, published code {revision[:12]}, "
              f"{args.workers} at a time", flush=True)
        ctx = multiprocessing.get_context("spawn")  # a fresh process per point: the published code seeds globals
        # SIGTERM as Ctrl-C: leaving the `with` below then terminates the pool (the default action would kill
        # this process alone and leave its workers training)
        signal.signal(signal.SIGTERM, signal.default_int_handler)
        with ctx.Pool(args.workers, maxtasksperchild=1) as pool:
            jobs = {int(row.trial_id): pool.apply_async(train_point, (str(code), float(row.alpha), float(row.threshold),
                                                                      args.sim_time, args.encoding, args.episodes,
                                                                      args.seed_index))
                    for row in todo.itertuples()}
            for done, (trial_id, job) in enumerate(jobs.items(), 1):
                out = job.get()
                metric, solved, to_solve = paper_metrics(out["returns"], REWARD_THRESHOLD)
                record = store.TrialRecord(
                    trial_id, "completed", None, socket.gethostname(), out["wall_time_s"], int(sum(out["returns"])),
                    out["returns"], metric, solved, to_solve, [],
                    {"published_best_average": out["best_average"], "published_best_after": out["best_after"],
                     "published_seed": out["seed"], "code_revision": revision})
                store.record_results(engine, sweep_id, [record], checkpoints)
                shown = "-" if metric is None else f"{metric:.2f}"  # None: fewer episodes than the window
                print(f"[{done}/{len(jobs)}] trial {trial_id}: metric {shown} "
                      f"({'solved' if solved else 'not solved'}), {out['wall_time_s']:.0f} s", flush=True)
                if args.export:  # after every point: what the repository keeps is never behind the database
                    export_sweep(engine, name, args.export)
        if args.export:
            export_sweep(engine, name, args.export)
            print(f"exported {name} to {args.export}")
    except KeyboardInterrupt:  # each point's result is one transaction: a write cut short is not stored
        done = int((load_trials(engine, name)["status"] == "completed").sum())
        print(f"interrupted: {done} of {len(points)} points have results (the points in training are lost); "
              "run the same command again to continue", file=sys.stderr)
        return 130
    finally:
        engine.dispose()
    return 0


def restore_from_export(engine: Any, sweep_id: int, name: str, export: str | None,
                        checkpoint_dir: Path) -> int:
    """Record the points an earlier run's export holds (same sweep, same published code) that the database
    lacks; how many. A missing export is a first run."""
    import pandas as pd

    from snnsweep.results import load_trials, store
    from snnsweep.results.export import read_export

    if not export or not Path(export).exists():
        return 0
    record, done = read_export(export)
    if record.get("name") != name or record.get("spec_hash") != store.sweep_by_name(engine, name).spec_hash:
        raise SystemExit(f"error: {export} holds another run (sweep {record.get('name')!r} or other arguments); "
                         "give another --export")
    trials = load_trials(engine, name)
    open_trials = trials[trials["status"] != "completed"]
    ids = dict(zip(open_trials["key"], open_trials["trial_id"]))
    records = [store.TrialRecord(int(ids[r.key]), "completed", None, None, float(r.wall_time_s), int(r.env_steps),
                                 list(r.returns), r.metric, bool(r.solved),
                                 None if pd.isna(r.episodes_to_solve) else int(r.episodes_to_solve), [], dict(r.extra))
               for r in done.itertuples() if r.status == "completed" and r.key in ids]
    if records:
        store.record_results(engine, sweep_id, records, checkpoint_dir)
    return len(records)


# -- the comparison ------------------------------------------------------------------------------


def compare(args: argparse.Namespace) -> int:
    from snnsweep.reproduction import interval_text, paired_points
    from snnsweep.results import load_export

    theirs, ours = load_export(args.theirs), load_export(args.ours)
    r = paired_points(theirs, ours)  # a: the published code, b: snnsweep
    if not r["pairs"]:
        raise SystemExit("error: the two exports have no finished grid point in common")
    both = r["solved_a"] - r["only_a"]
    print(f"{r['pairs']} shared points: solved by snnsweep {r['solved_b']}, by the published code {r['solved_a']} "
          f"(both {both}, only snnsweep {r['only_b']}, only published {r['only_a']}; "
          f"exact McNemar p = {r['mcnemar_p']:.3g})")
    print(f"metric, snnsweep minus published: {interval_text(r)} (mean, 95% CI over points)")
    if args.json:
        rows = r.pop("rows").rename(columns={"metric_a": "metric_published", "metric_b": "metric_ours",
                                             "solved_a": "solved_published", "solved_b": "solved_ours"})
        r["planes"] = {f"T{t} {e}": n for (t, e), n in r["planes"].items()}
        Path(args.json).write_text(json.dumps({**r, "rows": rows.to_dict("records")}, indent=1, default=str))
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="train the published DQN on grid points; results in a snnsweep database")
    t.add_argument("--code", required=True, help="a local copy of github.com/mahmoudakl/dsrl")
    t.add_argument("--sim-time", type=int, default=5)
    t.add_argument("--encoding", choices=("one-neuron", "two-neuron"), default="two-neuron")
    t.add_argument("--sample", type=int, default=40, help="points drawn from the 21 x 21 plane (step 0.05)")
    t.add_argument("--sample-seed", type=int, default=0)
    t.add_argument("--points", help="'alpha,threshold;...' instead of a sample")
    t.add_argument("--episodes", type=int, default=1000, help="the paper's 1,000 (the notebook sets 500)")
    t.add_argument("--seed-index", type=int, default=0, help="which of the published training seeds (its run 0)")
    t.add_argument("--workers", type=int, default=max(1, os.cpu_count() or 1))
    t.add_argument("--db", default="storage/published.db")
    t.add_argument("--name", help="the sweep's name (default published-dsrl-T<T>-<encoding>)")
    t.add_argument("--export", help="also write the sweep as a snnsweep export (.csv.gz) here")
    c = sub.add_parser("compare", help="point by point: snnsweep's export against the published code's")
    c.add_argument("--ours", required=True)
    c.add_argument("--theirs", required=True)
    c.add_argument("--json", help="also write the comparison as JSON here")
    args = parser.parse_args()
    if args.command == "train":
        if args.workers < 1 or args.episodes < 1 or not 2 <= args.sim_time <= 100:
            raise SystemExit("error: --workers and --episodes must be >= 1, --sim-time in 2..100")
        return train(args)
    return compare(args)


if __name__ == "__main__":
    sys.exit(main())
