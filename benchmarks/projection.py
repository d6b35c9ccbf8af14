"""The projected wall time of the paper's whole CartPole grid (16 populations of 121), shared by
bench_grid.py (from the real path's measured per-population rates) and bench_dqn.py `--project`
(from the training loop's steady-state rates).

Both take the work per population from a finished full-size run: the env-steps each member needs
over 1,000 episodes (`paper_steps`, `paper_longest`) and how the population's working set shrinks
as members finish (`tail_inflation`; bench_grid.py fits the cost of a step to the number of
members instead, `step_cost`); both schedule the 16 populations longest first on the workers, as the
driver does.
Not a benchmark itself (no bench_ prefix: `make bench` does not run it).
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

REPO = Path(__file__).resolve().parents[1]
TIMES = list(range(3, 11))
ENCODINGS = ["one-neuron", "two-neuron"]
PAPER_MEMBERS = 121
# env-steps per member over 1,000 episodes when no finished run is given: the middle of the 65-118k
# per trial measured on full-size T = 3 and T = 10 slices of the paper grid (published learning rule)
DEFAULT_PAPER_STEPS = 90_000
# the reproduction's full-size grid with the published learning rule, in two halves (docs/REPRODUCTION.md)
FULL_SIZE_RUNS = [REPO / "docs" / "reproduction" / f"cartpole-grid-{half}.csv.gz" for half in ("reproduce", "reproduce-long")]


def population_emulator_s(scores: pd.Series) -> list[float]:
    """Each trial's population's emulator scoring time (every scored member carries its population's wall)."""
    return [float(e["emulator_wall_s"]) if isinstance(e, dict) and "emulator_wall_s" in e else np.nan for e in scores]


def interpolated(means: pd.Series, path: str) -> dict[tuple[int, str], float]:
    """Per (T, encoding) means measured at some simulation times, interpolated linearly (held flat beyond)."""
    out = {}
    for e in ENCODINGS:
        known = {int(t): float(v) for (t, enc), v in means.items() if enc == e}
        if not known:
            raise SystemExit(f"{path}: no finished trials with encoding {e}")
        ts = sorted(known)
        for t in TIMES:
            out[(t, e)] = float(np.interp(t, ts, [known[k] for k in ts]))
    return out


def finished_trials(paths: Sequence[str | Path]) -> pd.DataFrame:
    """The completed trials of full-size runs: `snnsweep export` files, or CSVs with sim_time, encoding, env_steps."""
    from snnsweep.results.export import load_export

    frames = []
    for path in map(str, paths):
        if path.endswith(".csv.gz"):
            df = load_export(path)
            frames.append(df[df["status"] == "completed"])
        else:
            frames.append(pd.read_csv(path))
    df = pd.concat(frames, ignore_index=True)
    return df[df["env_steps"].notna()]


def paper_steps(paths: Sequence[str | Path] | None) -> tuple[dict[tuple[int, str], float], dict[tuple[int, str], float] | None, str]:
    """Mean env-steps per member at 1,000 episodes per (T, encoding), the emulator scoring seconds per
    population when the run scored its models (else None), and where the numbers come from."""
    if not paths:
        steps = {(t, e): DEFAULT_PAPER_STEPS for t in TIMES for e in ENCODINGS}
        return steps, None, f"default {DEFAULT_PAPER_STEPS:,}"
    df = finished_trials(paths)
    means = df.groupby(["sim_time", "encoding"])["env_steps"].mean()
    names = " + ".join(_shown(p) for p in paths)
    emulator = None
    if "emulator" in df:
        walls = df.assign(emulator_s=population_emulator_s(df["emulator"])).dropna(subset=["emulator_s"])
        if len(walls):
            emulator = interpolated(walls.groupby(["sim_time", "encoding"])["emulator_s"].max(), names)
    measured = sorted({int(t) for t, _ in means.index})
    return interpolated(means, names), emulator, (f"{names} (measured at T = {measured}, others interpolated, "
                                                  "held flat past the measured range)")


def paper_longest(paths: Sequence[str | Path] | None, steps: dict[tuple[int, str], float]) -> dict[tuple[int, str], float]:
    """The longest member's env-steps at 1,000 episodes per (T, encoding), interpolated like `paper_steps`
    (a population steps until its last member finishes); the mean where no finished run is given."""
    if not paths:
        return dict(steps)
    df = finished_trials(paths)
    return interpolated(df.groupby(["sim_time", "encoding"])["env_steps"].max(), " + ".join(_shown(p) for p in paths))


def step_cost(env_steps: Sequence[float], wall_s: Sequence[float]) -> tuple[float, float]:
    """(a, b) such that one step of a population with w members takes a + b * w seconds, fitted to
    when its members finished.

    Members step together, so the member that finished k-th did so at global step s_k and wall time
    t_k, and between two finishes the population had w_k members: t_k - t_(k-1) is about
    (s_k - s_(k-1)) (a + b w_k). Non-negative least squares over those segments. The first segment
    holds the steps before learning starts (cheaper), which biases a + b * w slightly low.
    """
    from scipy.optimize import nnls

    order = np.argsort(np.asarray(env_steps, dtype=float), kind="stable")
    s, t = np.asarray(env_steps, dtype=float)[order], np.asarray(wall_s, dtype=float)[order]
    rows, times, prev_s, prev_t, alive, i = [], [], 0.0, 0.0, s.size, 0
    while i < s.size:
        j = i
        while j < s.size and s[j] == s[i]:
            j += 1  # the members that finished at the same step
        end = float(t[i:j].max())
        if s[i] > prev_s:
            rows.append([s[i] - prev_s, (s[i] - prev_s) * alive])
            times.append(end - prev_t)
        prev_s, prev_t, alive, i = float(s[i]), end, alive - (j - i), j
    if not rows:
        return 0.0, 0.0
    (a, b), _ = nnls(np.array(rows), np.array(times))
    return float(a), float(b)


def _shown(path: str | Path) -> str:
    """A path as the reader typed it: relative to the repository when it lies inside it."""
    path = Path(path).resolve()
    return str(path.relative_to(REPO)) if path.is_relative_to(REPO) else str(path)


def shrinking_cost(member_steps: Sequence[float], full: int, solo_share: float) -> float:
    """Cost of training members that all start together and leave as their episode budgets run out,
    in units of one member-step at a full working set, over the members' own step count.

    All members step together, so while w members remain every global step costs w member-steps
    when w >= `full` (the working set at which throughput per member stops growing), and below
    that the cost falls linearly from `full` to `solo_share` x `full` at one member (the measured
    cost of a one-member step against a full working set's).
    """
    steps = np.sort(np.asarray(member_steps, dtype=float))
    if not steps.size:
        return 1.0
    cost, prev = 0.0, 0.0
    for i, s in enumerate(steps):
        w = steps.size - i
        per_step = w if w >= full else full * (solo_share + (1 - solo_share) * (w - 1) / max(1, full - 1))
        cost += (s - prev) * per_step
        prev = s
    return cost / steps.sum()


def tail_inflation(paths: Sequence[str | Path], full: int, solo_share: dict[int, float]) -> dict[tuple[int, str], float]:
    """Per (T, encoding): how much longer a 121-member population takes than its member-steps at a full
    working set would, from the plane's finished members' step counts (`shrinking_cost`), interpolated."""
    df = finished_trials(paths)
    known = {}
    for (t, e), g in df.groupby(["sim_time", "encoding"]):
        share = float(np.interp(int(t), sorted(solo_share), [solo_share[k] for k in sorted(solo_share)]))
        known[(int(t), e)] = shrinking_cost(g["env_steps"].to_numpy(), full, share)
    return interpolated(pd.Series(known), " + ".join(_shown(p) for p in paths))


def longest_first(durations: list[float], workers: int) -> float:
    """Makespan of the durations scheduled longest first on `workers` (the driver's order)."""
    loads = [0.0] * workers
    for d in sorted(durations, reverse=True):
        loads[loads.index(min(loads))] += d
    return max(loads)


def emit(result: dict, json_path: str | None) -> dict:
    """Print a benchmark's JSON summary, and write it to `json_path` if given."""
    import json

    text = json.dumps(result, indent=2)
    print(text)
    if json_path:
        Path(json_path).write_text(text + "\n")
    return result
