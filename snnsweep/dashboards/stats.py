"""The numbers behind the dashboards' tables: pure functions of the trials frame (no plotting).

Owns the paper's tables (threshold crossings, Table 1; the paired t-test, Table 3; firing rates,
Table 4), the per-simulation-time means (Fig. 4), percentile bands across seeds (Fig. 5), the
best configurations, and the Pareto front. Every function takes the frame that
`snnsweep.results.load_trials` returns (or a subset of it) and returns a tidy frame or a dict.
"""
from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

FINISHED = ("completed", "failed")

# Fig. 5 of the paper: mean with the 2nd-97th percentile band across seeds
BAND_PERCENTILES = (2.0, 97.0)
# Fig. 4: the middle half of the plane's combinations around the mean (a ±1 SD band ran past CartPole's cap
# of 200 where the plane splits into solved and failed combinations)
FIG4_BAND = (25.0, 75.0)


def series_label(row: dict, cols: Sequence[str]) -> str:
    """One readable label for a combination of split columns, e.g. "two-neuron · chip"."""
    parts = []
    for c in cols:
        v = row[c]
        if c == "sigma":
            parts.append(f"σ={v:g}")
        elif c == "sim_time":
            parts.append(f"T={int(v)}")
        else:
            parts.append(str(v))
    return " · ".join(parts)


def add_series(trials: pd.DataFrame, cols: Sequence[str]) -> pd.DataFrame:
    out = trials.copy()
    if not cols:
        out["series"] = "all"
        return out
    columns = [out[c].tolist() for c in cols]  # plain lists: row-wise pandas access is slow on big sweeps
    out["series"] = [series_label(dict(zip(cols, vals)), cols) for vals in zip(*columns)]
    return out


def crossing_counts(trials: pd.DataFrame, series_cols: Sequence[str] = ("encoding",)) -> pd.DataFrame:
    """Table 1: per simulation time and series, how many finished trials solved the task.

    A trial counts once it finished: completed trials by their `solved` flag; failed trials
    (e.g. a network that diverged) count as not solved, because the parameters did not learn the
    task. A completed trial without a metric (fewer episodes than the 100-episode window) cannot
    tell solved from not solved: it is `unmeasured` and left out of `total`, and a cell with nothing
    measured has percent NaN (shown as n/a, not 0%). Pending and running trials are left out.
    Columns: sim_time, series, solved, total, unmeasured, percent.
    """
    done = add_series(trials[trials["status"].isin(FINISHED)], series_cols)
    if done.empty:
        return pd.DataFrame(columns=["sim_time", "series", "solved", "total", "unmeasured", "percent"])
    completed = done["status"] == "completed"
    measured = ~completed | done["metric"].notna()
    solved = completed & measured & done["solved"].fillna(False).astype(bool)
    g = done.assign(_solved=solved, _measured=measured, _unmeasured=~measured).groupby(["sim_time", "series"],
                                                                                          sort=True)
    out = g.agg(solved=("_solved", "sum"), total=("_measured", "sum"), unmeasured=("_unmeasured", "sum"))
    out = out.reset_index().astype({"solved": int, "total": int, "unmeasured": int})
    out["percent"] = (100.0 * out["solved"] / out["total"]).where(out["total"] > 0)
    return out


def best_per_series(counts: pd.DataFrame, value: str = "percent") -> pd.Series:
    """Boolean mask over `counts`: the row(s) with the highest `value` within each series (ties all marked;
    a series where nothing scored above zero has no best)."""
    best = counts.groupby("series")[value].transform("max")
    return counts[value].eq(best) & counts[value].notna() & (best > 0)


def mean_metric_by_sim_time(trials: pd.DataFrame, series_cols: Sequence[str] = ("encoding",)) -> pd.DataFrame:
    """Fig. 4: mean (and std, count, the FIG4_BAND percentiles) of the metric over all parameter combinations
    per simulation time.

    Uses every finished trial that has a metric (a trial that failed before a full 100-episode
    window has none and is left out). Columns: sim_time, series, mean, std, n, lo, hi.
    """
    done = trials[trials["status"].isin(FINISHED) & trials["metric"].notna()]
    done = add_series(done, series_cols)
    if done.empty:
        return pd.DataFrame(columns=["sim_time", "series", "mean", "std", "n", "lo", "hi"])
    g = done.groupby(["sim_time", "series"], sort=True)["metric"]
    lo, hi = (g.quantile(q / 100.0).rename(name) for q, name in zip(FIG4_BAND, ("lo", "hi")))
    return g.agg(mean="mean", std="std", n="size").join(lo).join(hi).reset_index()


def grid_matrix(trials: pd.DataFrame, value: str = "metric") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(decays, thresholds, Z[threshold, decay]) of one grid slice; seeds averaged, missing cells NaN."""
    done = trials[trials[value].notna()]
    decays = np.sort(trials["alpha"].dropna().unique())
    thresholds = np.sort(trials["threshold"].dropna().unique())
    z = np.full((thresholds.size, decays.size), np.nan)
    if not done.empty:
        cell = done.groupby(["threshold", "alpha"])[value].mean()
        ti = {v: i for i, v in enumerate(thresholds)}
        di = {v: i for i, v in enumerate(decays)}
        for (th, a), v in cell.items():
            z[ti[th], di[a]] = float(v)
    return decays, thresholds, z


CELL_OPEN = "not run yet"  # pending or running: the cell may still get a value
CELL_FAILED = "failed"
CELL_NO_METRIC = "no metric"  # completed, but too short for the 100-episode window


def cell_states(trials: pd.DataFrame, decays, thresholds) -> np.ndarray:
    """Why a grid cell [threshold, decay] has no metric: '' (it has one), CELL_OPEN, CELL_FAILED or
    CELL_NO_METRIC; None where the grid has no trial at all. An open trial wins over a failed seed
    (the cell may still be measured), a failure over a run too short to have a metric."""
    state = np.full((len(thresholds), len(decays)), None, dtype=object)
    ti = {v: i for i, v in enumerate(thresholds)}
    di = {v: i for i, v in enumerate(decays)}
    rank = {"": 3, CELL_OPEN: 2, CELL_FAILED: 1, CELL_NO_METRIC: 0}
    cols = [trials[c].tolist() for c in ("threshold", "alpha", "status", "metric")]
    for th, a, status, metric in zip(*cols):
        if th not in ti or a not in di:
            continue
        if pd.notna(metric):
            s = ""
        elif status in ("pending", "running"):
            s = CELL_OPEN
        elif status == "failed":
            s = CELL_FAILED
        else:
            s = CELL_NO_METRIC
        cur = state[ti[th], di[a]]
        if cur is None or rank[s] > rank[cur]:
            state[ti[th], di[a]] = s
    return state


# --- TD3 ------------------------------------------------------------------------------------

def percentile_band(curves: Iterable[tuple[Sequence[float], Sequence[float]]],
                    percentiles: tuple[float, float] = BAND_PERCENTILES) -> pd.DataFrame:
    """Mean and percentile band across seeds of curves given as (x, y) pairs, aligned on x.

    A point is used where at least one seed has it (a running sweep has seeds at different
    progress); `n` says how many seeds contributed. Columns: x, mean, lo, hi, n.
    """
    series = [pd.Series(np.asarray(y, dtype=float), index=np.asarray(x)) for x, y in curves]
    series = [s[~s.index.duplicated(keep="last")] for s in series if len(s)]
    if not series:
        return pd.DataFrame(columns=["x", "mean", "lo", "hi", "n"])
    m = pd.concat(series, axis=1).sort_index()
    vals = m.to_numpy(dtype=float)
    n = np.sum(~np.isnan(vals), axis=1)
    with np.errstate(all="ignore"):
        lo, hi = np.nanpercentile(vals, percentiles, axis=1)
    return pd.DataFrame({"x": m.index.to_numpy(), "mean": np.nanmean(vals, axis=1), "lo": lo, "hi": hi, "n": n})


def eval_curve(extra) -> tuple[list[float], list[float]]:
    """(steps, mean returns) of a TD3 trial's evaluation curve, empty when it has none yet."""
    curve = (extra or {}).get("eval_curve") or []
    return [float(p[0]) for p in curve], [float(p[1]) for p in curve]


@dataclass
class PairedTest:
    """Table 3 row: dependent t-test of training rewards, variant a vs variant b (t, p NaN and `reason`
    set when the test cannot be computed for this environment)."""

    env_id: str
    a: str
    b: str
    n_pairs: int
    n_seeds_a: int
    n_seeds_b: int
    mean_a: float
    mean_b: float
    t: float
    p: float
    reason: str = ""


def paired_training_ttest(trials: pd.DataFrame, a: str = "snn-uniform", b: str = "snn-random") -> list[PairedTest]:
    """Table 3: scipy.stats.ttest_rel of the training rewards of variant `a` against variant `b`, per env.

    Pairs: episode k of `a` with episode k of `b`, each the mean over that variant's seeds of the
    k-th training episode's return, for k up to the shortest curve among all those seeds (a TD3
    budget is counted in steps, so seeds differ in their number of episodes). t < 0 means `a`
    earned less than `b`, the paper's sign convention for uniform vs random. An environment with
    trials of either variant but no test (one variant not completed, fewer than two pairs) gets a
    row with the reason.
    """
    from scipy import stats as sps  # imported here: scipy.stats costs a second at start-up

    out = []
    for env_id, g in trials[trials["variant"].isin((a, b))].groupby("env_id", sort=True):
        done = g[g["status"] == "completed"]
        ra = [np.asarray(r, float) for r in done.loc[done["variant"] == a, "returns"] if r is not None and len(r)]
        rb = [np.asarray(r, float) for r in done.loc[done["variant"] == b, "returns"] if r is not None and len(r)]
        k = min(min(len(r) for r in ra), min(len(r) for r in rb)) if ra and rb else 0
        missing = [v for v, r in ((a, ra), (b, rb)) if not r]
        if missing:
            reason = f"no completed {' or '.join(missing)} trial with a training curve yet"
        elif k < 2:
            reason = ("1 pair: the shortest seed trained one episode, and the test needs at least 2 paired "
                      "episodes (a longer budget gives more)")
        else:
            reason = ""
        if reason:
            out.append(PairedTest(str(env_id), a, b, int(k), len(ra), len(rb), np.nan, np.nan, np.nan, np.nan,
                                  reason))
            continue
        ma = np.mean([r[:k] for r in ra], axis=0)
        mb = np.mean([r[:k] for r in rb], axis=0)
        res = sps.ttest_rel(ma, mb)
        out.append(PairedTest(str(env_id), a, b, int(k), len(ra), len(rb), float(ma.mean()), float(mb.mean()),
                              float(res.statistic), float(res.pvalue)))
    return out


@dataclass
class SeedPairedTest:
    """Variant a vs variant b on their final evaluations, paired by seed (the test a reviewer accepts:
    one number per independent run, not hundreds of correlated episodes of the same runs)."""

    env_id: str
    a: str
    b: str
    n_pairs: int
    mean_a: float
    mean_b: float
    mean_diff: float  # a - b, over the paired seeds
    sd_diff: float
    t: float  # paired t statistic, n_pairs - 1 degrees of freedom
    p: float  # two-sided
    d_z: float  # effect size: mean difference over the standard deviation of the differences
    wilcoxon_p: float  # exact two-sided signed-rank p (with 5 pairs it cannot go below 0.0625)


def paired_seed_test(trials: pd.DataFrame, a: str = "snn-uniform", b: str = "snn-random") -> list[SeedPairedTest]:
    """Per environment: the final-evaluation `metric` of `a` and `b`, paired by seed (seeds both completed)."""
    from scipy import stats as sps

    out = []
    done = trials[(trials["status"] == "completed") & trials["metric"].notna()]
    for env_id, g in done[done["variant"].isin((a, b))].groupby("env_id", sort=True):
        ma = g[g["variant"] == a].set_index("seed")["metric"]
        mb = g[g["variant"] == b].set_index("seed")["metric"]
        seeds = sorted(set(ma.index) & set(mb.index))
        if len(seeds) < 2:
            continue
        xa, xb = ma.loc[seeds].to_numpy(float), mb.loc[seeds].to_numpy(float)
        diff = xa - xb
        sd = float(diff.std(ddof=1))
        t = sps.ttest_rel(xa, xb)
        w = sps.wilcoxon(xa, xb) if np.any(diff != 0) else None
        out.append(SeedPairedTest(str(env_id), a, b, len(seeds), float(xa.mean()), float(xb.mean()), float(diff.mean()),
                                  sd, float(t.statistic), float(t.pvalue), float(diff.mean() / sd) if sd > 0 else np.nan,
                                  float(w.pvalue) if w is not None else 1.0))
    return out


def firing_rate_table(trials: pd.DataFrame) -> pd.DataFrame:
    """Table 4: mean firing rate per env, variant and hidden layer over completed spiking trials (fractions).

    Columns: env_id, variant, n, l1_mean, l1_std, l2_mean, l2_std.
    """
    snn = trials[(trials["status"] == "completed") & (trials["network"] == "snn")]
    snn = snn[snn["firing_rate_l1"].notna() | snn["firing_rate_l2"].notna()]
    if snn.empty:
        return pd.DataFrame(columns=["env_id", "variant", "n", "l1_mean", "l1_std", "l2_mean", "l2_std"])
    g = snn.groupby(["env_id", "variant"], sort=True)
    return g.agg(
        n=("trial_id", "size"),
        l1_mean=("firing_rate_l1", "mean"),
        l1_std=("firing_rate_l1", "std"),
        l2_mean=("firing_rate_l2", "mean"),
        l2_std=("firing_rate_l2", "std"),
    ).reset_index()


def pareto_mask(maximise: Sequence[float], minimise: Sequence[float]) -> np.ndarray:
    """Points not dominated by any other (higher-or-equal `maximise` and lower-or-equal `minimise`, one strictly)."""
    x = np.asarray(maximise, float)
    y = np.asarray(minimise, float)
    ok = ~(np.isnan(x) | np.isnan(y))
    mask = np.zeros(x.size, bool)
    for i in np.flatnonzero(ok):
        dominated = ok & (x >= x[i]) & (y <= y[i]) & ((x > x[i]) | (y < y[i]))
        mask[i] = not dominated.any()
    return mask


# --- time and throughput ----------------------------------------------------------------------

@dataclass
class TimeUse:
    """What a sweep's finished trials cost, from the timestamps and durations the driver stores.

    wall_s: first trial start to last trial finish. active_s: the part of it with a population
    training (a pause between an interruption and its resume is not). busy_s: the workers' measured
    durations summed once per population run (its members train together in one task on one core;
    summing per trial would count a run once per member). None where nothing was recorded.
    """

    wall_s: float | None
    active_s: float | None
    busy_s: float | None
    env_steps: int | None
    runs: int
    runs_without_duration: int

    @property
    def steps_per_s(self) -> float | None:
        return self.env_steps / self.wall_s if self.env_steps and self.wall_s else None

    @property
    def steps_per_busy_s(self) -> float | None:
        return self.env_steps / self.busy_s if self.env_steps and self.busy_s else None


ENDED = ("completed", "failed", "pruned")


def _run_key(population, started, extra) -> tuple:
    """One population run: an Optuna trial (its seeds train together), else the members the driver
    marked running in one statement (same population label, same start)."""
    number = (extra or {}).get("optuna_trial") if isinstance(extra, dict) else None
    if number is not None:
        return ("optuna", number)
    return ("population", population, None if pd.isna(started) else pd.Timestamp(started))


def time_use(trials: pd.DataFrame) -> TimeUse:
    """Wall time, active time, cores' busy time and environment steps of the trials that ended."""
    ended = trials[trials["status"].isin(ENDED)]
    started = pd.to_datetime(ended["started_at"])
    finished = pd.to_datetime(ended["finished_at"])
    runs: dict[tuple, list[float | None]] = {}
    spans: list[tuple[pd.Timestamp, pd.Timestamp]] = []
    cols = [ended[c].tolist() for c in ("population", "extra", "wall_time_s")]
    for pop, extra, wall, st, fi in zip(*cols, started.tolist(), finished.tolist()):
        measured = float(wall) if wall is not None and pd.notna(wall) and wall > 0 else None
        if measured is None and pd.notna(st) and pd.notna(fi):  # a pruned or failed run: its timestamps
            measured = max(0.0, (fi - st).total_seconds())
        runs.setdefault(_run_key(pop, st, extra), []).append(measured)
        if pd.notna(st) and pd.notna(fi):
            spans.append((st, fi))
    durations = [max((d for d in ds if d is not None), default=None) for ds in runs.values()]
    known = [d for d in durations if d is not None]
    wall = active = None
    if spans:
        spans.sort()
        wall = (max(f for _, f in spans) - spans[0][0]).total_seconds()
        active, (cur_s, cur_f) = 0.0, spans[0]
        for st, fi in spans[1:]:  # union of the intervals
            if st > cur_f:
                active += (cur_f - cur_s).total_seconds()
                cur_s, cur_f = st, fi
            else:
                cur_f = max(cur_f, fi)
        active += (cur_f - cur_s).total_seconds()
    steps = pd.to_numeric(ended["env_steps"], errors="coerce")
    return TimeUse(wall_s=wall, active_s=active, busy_s=float(sum(known)) if known else None,
                   env_steps=int(steps.sum()) if steps.notna().any() else None, runs=len(runs),
                   runs_without_duration=len(durations) - len(known))
