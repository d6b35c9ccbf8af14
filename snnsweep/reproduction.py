"""docs/REPRODUCTION.md's tables and figures, recomputed from the sweep exports kept beside it.

Every number in the document's generated blocks comes from here, computed from the exported
results (`snnsweep export`, read back with `snnsweep.results.load_export`), never typed in:

    python -m snnsweep.reproduction            # rewrite docs/REPRODUCTION.md's blocks and docs/reproduction/figures
    python -m snnsweep.reproduction --check    # exit 1 if the document differs from what the exports give

A generated block sits between `<!-- generated: NAME -->` and `<!-- end: NAME -->`; the prose
around the blocks is written by hand and says what the numbers mean.
"""
from __future__ import annotations

import argparse
import re
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy.stats import binomtest, chi2

from snnsweep.dashboards import paper_values, stats
from snnsweep.results import crossing_counts, emulator_summary
from snnsweep.results.export import export_artifacts, load_export

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "REPRODUCTION.md"
EXPORTS = ROOT / "docs" / "reproduction"
# the exports, by sweep name. The grid on today's default path (the native kernels): the plane at step 0.05
# (21 x 21 points per T and encoding) at T = 3 and 5, which holds the 11 x 11 plane (step 0.1) and every
# 19-value candidate for the paper's 19 x 19 plane, per axis 0.05..0.95, 0..0.9 or 0.1..1.0; and the 11 x 11
# plane at the other six T. Table 1, Fig. 3, Fig. 4 and the claims come from the 11 x 11 plane of both.
FINE_SWEEP = "cartpole-grid-reproduce-fine"
# the plane at step 0.05 at the other six T (4, 6-10), trained on another processor (AVX-512 against the
# AVX2 one that trained the 11 x 11 plane there): its planes join the 19 x 19 fit as each finishes, and its
# 0.1-step points pair with the 11 x 11 run's as a check across instruction sets
FINE_REST_SWEEP = "cartpole-grid-reproduce-fine-rest"
FINE_AXES = {"0.05-0.95": range(1, 20), "0-0.9": range(0, 19), "0.1-1": range(2, 21)}  # steps of 0.05 (k / 20)
REST_SWEEP = "cartpole-grid-reproduce-rest"
# the 11 x 11 grid as first trained on the torch path (T = 3, 5 and T = 7, 10), kept for the old-vs-new
# pairing and as the partner of the two slices trained beside it: the learning-rule slice (T = 5 two-neuron,
# bootstrapping through the time limit) and the start-state slice
OLD_SWEEPS = ("cartpole-grid-reproduce", "cartpole-grid-reproduce-long")
RULE_SWEEP = "cartpole-grid-reproduce-bootstrap"
FIXED_START_SWEEP = "cartpole-grid-reproduce-fixed-start"
# a gap of at most this many combined standard deviations (both shares' binomial noise) is read as agreement
AGREE_SDS = 2.0
# Section 4: each environment's `snnsweep td3 ENV --preset reproduce` (Fig. 5, Tables 3 and 4)
TD3_SWEEPS = ("td3-pendulum-reproduce", "td3-hopper-reproduce", "td3-halfcheetah-reproduce", "td3-ant-reproduce")
# the published code (github.com/mahmoudakl/dsrl) on sampled points of the plane at step 0.05, trained by
# benchmarks/published_grid_points.py: its T = 5 two-neuron sample, and the same points one-neuron as a control
PUBLISHED_SWEEPS = ("published-dsrl-T5-two-neuron", "published-dsrl-T5-one-neuron")
# the ANN "has plateaued" from the first evaluation after which its seed-mean never falls below
# its final level (mean of the last three evaluations) by more than this share of its total gain
PLATEAU_SHARE = 0.1


@dataclass
class Exports:
    """The exported trials the document is computed from: the CartPole grid and the TD3 comparison."""

    grid: pd.DataFrame  # the 11 x 11 plane on today's path, every T (the fine plane's 0.1 steps and the rest)
    td3: pd.DataFrame
    rule: pd.DataFrame = field(default_factory=pd.DataFrame)  # the learning-rule slice
    fixed_start: pd.DataFrame = field(default_factory=pd.DataFrame)  # the start-state slice
    fine: pd.DataFrame = field(default_factory=pd.DataFrame)  # the plane at step 0.05, every T trained so far
    old: pd.DataFrame = field(default_factory=pd.DataFrame)  # the 11 x 11 plane on the torch path
    published: pd.DataFrame = field(default_factory=pd.DataFrame)  # the published code on sampled points
    td3_rasters: dict[str, bytes] = field(default_factory=dict)  # trial key -> its raster.npz (Fig. 6)


def _load(sweeps: tuple[str, ...], folder: Path) -> pd.DataFrame:
    files = [folder / f"{name}.csv.gz" for name in sweeps if (folder / f"{name}.csv.gz").exists()]
    if not files:
        return pd.DataFrame()
    return pd.concat([load_export(f) for f in files], ignore_index=True)


def coarse(plane: pd.DataFrame) -> pd.DataFrame:
    """The 11 x 11 plane (alpha and threshold in steps of 0.1) within a plane at step 0.05."""
    return plane[(_lattice(plane, "alpha") % 2 == 0) & (_lattice(plane, "threshold") % 2 == 0)]


def load_exports(folder: Path = EXPORTS) -> Exports:
    fine = _load((FINE_SWEEP, FINE_REST_SWEEP), folder)
    first = fine[fine["sweep"] == FINE_SWEEP] if not fine.empty else fine  # T = 3 and 5: their 11 x 11 plane
    parts = [t for t in (coarse(first) if not first.empty else first, _load((REST_SWEEP,), folder)) if not t.empty]
    grid = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()
    rasters = {key: files["raster.npz"] for name in TD3_SWEEPS if (folder / f"{name}.csv.gz").exists()
               for key, files in export_artifacts(folder / f"{name}.csv.gz").items() if "raster.npz" in files}
    return Exports(grid=grid, td3=_load(TD3_SWEEPS, folder), rule=_load((RULE_SWEEP,), folder), fine=fine,
                   fixed_start=_load((FIXED_START_SWEEP,), folder),
                   old=_load(OLD_SWEEPS, folder), published=_load(PUBLISHED_SWEEPS, folder), td3_rasters=rasters)


def _md(frame: pd.DataFrame, formats: dict[str, str]) -> str:
    """A markdown table: columns in order, each formatted with its format (or str)."""
    head = "| " + " | ".join(frame.columns) + " |"
    rule = "|" + "|".join("---:" if c in formats else "---" for c in frame.columns) + "|"
    rows = []
    for _, r in frame.iterrows():
        cells = []
        for c in frame.columns:
            v = r[c]
            cells.append("n/a" if v is None or (not isinstance(v, (list, dict)) and pd.isna(v)) else
                         (formats[c].format(v) if c in formats else str(v)))
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join([head, rule, *rows])


def whole_planes(trials: pd.DataFrame) -> pd.DataFrame:
    """The trials of the (T, encoding) planes that have finished. The share or the mean of a plane still
    training is not the paper's (the driver trains a plane in grid order, so its first finished points are
    one corner of it): Table 1, its claims and Fig. 4 wait for the whole plane; progress_block counts the rest."""
    done = trials["status"].isin(["completed", "failed"])
    return trials[done.groupby([trials["sim_time"], trials["encoding"]]).transform("all")]


def combined_sd(ours: float, n: int, paper: float) -> float:
    """In points: the binomial sampling noise of our share (n points) and the paper's (its 361), combined; each
    share is one seed per point, so each carries its own noise."""
    p, q = ours / 100, paper / 100
    return 100 * (p * (1 - p) / n + q * (1 - q) / paper_values.TABLE1_GRID) ** 0.5


def _gap(ours: float, n: int, paper: float | None) -> float | None:
    """Our share's distance from the paper's in combined standard deviations (None without a paper value)."""
    if paper is None:
        return None
    sd = combined_sd(ours, n, paper)
    return (ours - paper) / sd if sd > 0 else None


def table1(trials: pd.DataFrame, fine: pd.DataFrame | None = None) -> pd.DataFrame:
    """Table 1: per simulation time and encoding, the share of the (whole) plane that crossed 195, beside the
    paper's and its gap in combined standard deviations; with `fine` (the plane at step 0.05) also the share
    of the 19 x 19 candidate that fits the paper best, where that plane has finished."""
    finished = whole_planes(trials)
    counts = crossing_counts(finished)
    counts["paper %"] = [paper_values.table1(t, e) for t, e in zip(counts["sim_time"], counts["encoding"])]
    counts["difference (points)"] = counts["percent_solved"] - counts["paper %"]
    counts["gap (SDs)"] = [_gap(o, n, p) for o, n, p in zip(counts["percent_solved"], counts["trials"], counts["paper %"])]
    columns = ["T", "encoding", "trials", "solved", "ours %", "paper %", "difference (points)", "gap (SDs)"]
    counts = counts.rename(columns={"sim_time": "T", "percent_solved": "ours %", "mean_metric": "mean metric (Fig. 4)"})
    best = best_candidate(fine) if fine is not None and not fine.empty else None
    if best is not None:
        shares = fine_plane(fine).query("plane == @best").set_index(["T", "encoding"])
        key = list(zip(counts["T"], counts["encoding"]))
        counts["19 x 19 %"] = [shares["ours %"].get(k) for k in key]
        counts["19 x 19 gap (SDs)"] = [shares["gap (SDs)"].get(k) for k in key]
        columns += ["19 x 19 %", "19 x 19 gap (SDs)"]
    return counts[[*columns, "mean metric (Fig. 4)"]]


def table1_block(trials: pd.DataFrame, fine: pd.DataFrame | None = None) -> str:
    if trials.empty:
        return "No exported CartPole results yet."
    t = table1(trials, fine)
    best = best_candidate(fine) if fine is not None and not fine.empty else None
    text = _md(t, {"trials": "{:d}", "solved": "{:d}", "ours %": "{:.2f}", "paper %": "{:.2f}",
                   "difference (points)": "{:+.2f}", "gap (SDs)": "{:+.1f}", "19 x 19 %": "{:.2f}",
                   "19 x 19 gap (SDs)": "{:+.1f}", "mean metric (Fig. 4)": "{:.1f}"})
    if best is None:
        return text
    return (f"{text}\n\nThe 19 x 19 columns: the candidate for the paper's plane that fits its shares best over every "
            f"finished plane at step 0.05 (least sum of squared gaps), {best.removeprefix('19 x 19: ')}; n/a where the "
            "plane at step 0.05 was not trained.")


def progress_block(trials: pd.DataFrame) -> str:
    """How much of the planned grid the exports hold, per simulation time and encoding."""
    if trials.empty:
        return "No exported CartPole results yet."
    g = trials.groupby(["sim_time", "encoding"])
    frame = pd.DataFrame({
        "trials": g.size(), "completed": g["status"].apply(lambda s: int((s == "completed").sum())),
        "failed": g["status"].apply(lambda s: int((s == "failed").sum())),
        "env-steps per trial (median)": g["env_steps"].median(),
    }).reset_index().rename(columns={"sim_time": "T"})
    return _md(frame, {"trials": "{:d}", "completed": "{:d}", "failed": "{:d}", "env-steps per trial (median)": "{:,.0f}"})


def _lattice(t: pd.DataFrame, column: str) -> pd.Series:
    """A plane's alpha or threshold as its step on the 0.05 lattice (k / 20): the planes' floats differ in spelling."""
    return (t[column] * 20).round().astype(int)


def fine_subsets(plane: pd.DataFrame) -> list[tuple[str, pd.DataFrame]]:
    """One finished 21 x 21 plane's subsets: itself, the 11 x 11 plane (step 0.1) and the nine 19 x 19
    candidates for the paper's plane (one 19-value range for alpha = beta, one for the threshold)."""
    ka, kt = _lattice(plane, "alpha"), _lattice(plane, "threshold")
    subsets = [("21 x 21 (step 0.05)", plane), ("11 x 11 (step 0.1)", plane[(ka % 2 == 0) & (kt % 2 == 0)])]
    for a_name, a_range in FINE_AXES.items():
        for t_name, t_range in FINE_AXES.items():
            subsets.append((f"19 x 19: alpha {a_name}, threshold {t_name}", plane[ka.isin(a_range) & kt.isin(t_range)]))
    return subsets


def fine_plane(trials: pd.DataFrame) -> pd.DataFrame:
    """Per finished (T, encoding) plane of the step-0.05 sweep and per subset: the share that crossed 195
    beside the paper's, and the gap in combined standard deviations (the binomial sampling noise of both
    shares, each from one seed per point: ours over its points, the paper's over 361)."""
    rows = []
    for (sim_time, encoding), plane in whole_planes(trials).groupby(["sim_time", "encoding"]):
        paper = paper_values.table1(sim_time, encoding)
        for name, sub in fine_subsets(plane):
            n, solved = len(sub), int(sub["solved"].fillna(False).astype(bool).sum())
            ours = 100.0 * solved / n
            row = {"T": int(sim_time), "encoding": encoding, "plane": name, "points": n, "solved": solved,
                   "ours %": ours, "paper %": paper, "paper count": None, "difference (points)": None,
                   "combined SD (points)": None, "gap (SDs)": None}
            if paper is not None:
                row.update({"paper count": round(paper * paper_values.TABLE1_GRID / 100),
                            "difference (points)": ours - paper, "combined SD (points)": combined_sd(ours, n, paper),
                            "gap (SDs)": _gap(ours, n, paper)})
            rows.append(row)
    return pd.DataFrame(rows)


def best_candidate(fine: pd.DataFrame) -> str | None:
    """The 19 x 19 candidate whose shares sit closest to the paper's over every finished plane at step 0.05
    (least sum of squared gaps in combined standard deviations); None before a plane has finished."""
    fit = candidate_fit(fine)
    return None if fit.empty else f"19 x 19: {fit['candidate'].iloc[0]}"


def candidate_fit(fine: pd.DataFrame) -> pd.DataFrame:
    """Per 19 x 19 candidate for the paper's plane: its gap at every finished plane at step 0.05, the sum of their
    squares and that sum's chi-square p with one degree of freedom per plane. Each gap is a difference of two
    binomial shares over its combined standard deviation, so if the candidate were the paper's plane and our
    training gave the paper's distribution, the sum would follow a chi-square law; a small p rejects the two
    together, not either alone. Best fit first."""
    table = fine_plane(fine)
    table = table[table["plane"].str.startswith("19 x 19") & table["gap (SDs)"].notna()] if not table.empty else table
    if table.empty:
        return pd.DataFrame()
    table = table.assign(where=[f"T = {t} {e}" for t, e in zip(table["T"], table["encoding"])],
                         gap=table["gap (SDs)"].astype(float))
    # candidates in fine_subsets' order, so that a tie goes to the first of them
    gaps = table.pivot(index="plane", columns="where", values="gap").loc[
        list(dict.fromkeys(table["plane"])), list(dict.fromkeys(table["where"]))]
    squares = (gaps**2).sum(axis=1)
    within = (gaps.abs() <= AGREE_SDS).sum(axis=1)
    wide = gaps.assign(**{"planes within 2 SDs": [f"{int(k)} of {gaps.shape[1]}" for k in within],
                          "sum of squared gaps": squares, "p (chi-square)": chi2.sf(squares, df=gaps.shape[1])})
    wide = wide.sort_values("sum of squared gaps", kind="stable")
    return wide.reset_index().rename(columns={"plane": "candidate"}).assign(
        candidate=lambda f: f["candidate"].str.removeprefix("19 x 19: "))


def _of_fine(exports: Exports, table: Callable[[pd.DataFrame], pd.DataFrame]) -> pd.DataFrame:
    """A table of the planes at step 0.05 (empty before their export exists)."""
    return table(exports.fine) if not exports.fine.empty else pd.DataFrame()


def candidate_fit_block(exports: Exports) -> str:
    fit = _of_fine(exports, candidate_fit)
    if fit.empty:
        return "No plane at step 0.05 has finished yet."
    gaps = [c for c in fit.columns if c.startswith("T = ")]
    return _md(fit, {**{c: "{:+.1f}" for c in gaps}, "sum of squared gaps": "{:.1f}", "p (chi-square)": "{:.2g}"})


def fine_plane_block(exports: Exports) -> str:
    if exports.fine.empty:
        return "No export of the step-0.05 plane yet."
    done = exports.fine["status"].isin(["completed", "failed"])
    progress = exports.fine.assign(done=done).groupby(["sim_time", "encoding"])["done"].agg(["size", "sum"])
    lines = ["Trained so far: " + "; ".join(f"T = {t} {e}: {int(d)} of {int(n)}" for (t, e), (n, d) in progress.iterrows())
             + "."]
    table = fine_plane(exports.fine)
    if table.empty:
        return "\n".join([*lines, "", "No (T, encoding) plane of it has finished yet."])
    return "\n".join([*lines, "", _md(table, {"points": "{:d}", "solved": "{:d}", "ours %": "{:.2f}", "paper %": "{:.2f}",
                                            "paper count": "{:.0f}", "difference (points)": "{:+.2f}",
                                            "combined SD (points)": "{:.2f}", "gap (SDs)": "{:+.1f}"})])


# the plane's edges, each a row (alpha = beta fixed) or a column (threshold fixed) of 21 points: the ones the
# nine 19-value candidates keep or drop, as steps of 0.05 (k / 20)
EDGES = {"alpha": (0, 1, 20), "threshold": (0, 1, 19, 20)}


def fine_edges(fine: pd.DataFrame) -> pd.DataFrame:
    """Per finished plane at step 0.05: how many of the 21 points of each edge row and column cross 195 (the
    rows and columns that decide how the candidates for the paper's plane differ)."""
    rows = []
    for (sim_time, encoding), plane in whole_planes(fine).groupby(["sim_time", "encoding"]):
        solved = plane["solved"].fillna(False).astype(bool)
        row: dict[str, Any] = {"T": int(sim_time), "encoding": encoding}
        for column, steps in EDGES.items():
            k = _lattice(plane, column)
            row.update({f"{column} {step / 20:g}": int(solved[k == step].sum()) for step in steps})
        rows.append(row)
    return pd.DataFrame(rows)


def fine_edges_block(exports: Exports) -> str:
    table = _of_fine(exports, fine_edges)
    if table.empty:
        return "No plane at step 0.05 has finished yet."
    counts = [c for c in table.columns if c not in ("T", "encoding")]
    return _md(table, dict.fromkeys(counts, "{:d}")) + "\n\nEach cell: points of that row or column (21) that cross 195."


def encoding_gain(fine: pd.DataFrame) -> pd.DataFrame:
    """Per simulation time whose two planes at step 0.05 have finished: what the two-neuron encoding adds to
    the one-neuron share (points), on the 21 x 21 and 11 x 11 planes, over the nine 19 x 19 candidates and on
    the best-fitting one, beside the paper's; the best fit's gap in combined standard deviations (the four
    shares' binomial noise, each one seed per point, counted as independent)."""
    table = fine_plane(fine)
    if table.empty:
        return pd.DataFrame()
    best = best_candidate(fine)
    rows = []
    for sim_time, at in table.groupby("T"):
        share = at.pivot(index="plane", columns="encoding", values="ours %")
        if not {"one-neuron", "two-neuron"} <= set(share.columns):
            continue
        n = at.pivot(index="plane", columns="encoding", values="points")
        gain = share["two-neuron"] - share["one-neuron"]
        on_candidates = gain[gain.index.str.startswith("19 x 19")]
        one, two = (paper_values.table1(sim_time, e) for e in ("one-neuron", "two-neuron"))
        row = {"T": int(sim_time), "21 x 21": gain["21 x 21 (step 0.05)"], "11 x 11": gain["11 x 11 (step 0.1)"],
               "19 x 19 candidates": f"{on_candidates.min():+.1f} to {on_candidates.max():+.1f}",
               "best fit": gain[best], "paper": None, "best fit vs paper (SDs)": None}
        if one is not None and two is not None:
            # the gain's noise: each encoding's share against the paper's (combined_sd), the two added in quadrature
            sd = sum(combined_sd(share.loc[best, e], n.loc[best, e], paper) ** 2
                     for e, paper in (("one-neuron", one), ("two-neuron", two))) ** 0.5
            row.update({"paper": two - one, "best fit vs paper (SDs)": (gain[best] - (two - one)) / sd})
        rows.append(row)
    return pd.DataFrame(rows)


def encoding_gain_block(exports: Exports) -> str:
    table = _of_fine(exports, encoding_gain)
    if table.empty:
        return "No simulation time has both planes at step 0.05 finished yet."
    text = _md(table, {"21 x 21": "{:+.1f}", "11 x 11": "{:+.1f}", "best fit": "{:+.1f}", "paper": "{:+.1f}",
                       "best fit vs paper (SDs)": "{:+.1f}"})
    best = best_candidate(exports.fine).removeprefix("19 x 19: ")
    return (f"{text}\n\nTwo-neuron share minus one-neuron share, in points, on the planes at step 0.05, their "
            f"0.1-step subset and the 19 x 19 candidates; best fit: {best}.")

EMULATOR_COLUMNS = {"scored": "models", "float_return": "float return",
                    "float_same_timing_return_mean": "float return, chip timing", "emulated_return": "emulated return",
                    "retention_mean": "retention (mean)", "retention_min": "retention (min)",
                    "retention_same_timing": "retention vs float in chip timing",
                    "energy_nj_est": "energy / inference, nJ (est.)", "ann_energy_nj_est": "ANN MACs, nJ (est.)"}


def emulator_table(trials: pd.DataFrame, keys: dict[str, str], energy: str) -> str | None:
    """The emulator's scores per `keys` (column -> its header), beside the float model run in the chip's timing
    too: what the timing alone costs, apart from the integers. None without scores."""
    summary = emulator_summary(trials, tuple(keys)) if not trials.empty else pd.DataFrame()
    if summary.empty:
        return None
    scored = trials[trials["emulator"].notna()]
    same = pd.DataFrame([{k: (e or {}).get(k) for k in ("float_same_timing_return_mean", "retention_same_timing")}
                         for e in scored["emulator"]], index=scored.index)
    same = pd.concat([scored[list(keys)], same], axis=1).groupby(list(keys), dropna=False).mean().reset_index()
    summary = summary.merge(same, on=list(keys), how="left")[[*keys, *EMULATOR_COLUMNS]]
    summary = summary.rename(columns={**keys, **EMULATOR_COLUMNS})
    return _md(summary, {"models": "{:d}", "float return": "{:.1f}", "emulated return": "{:.1f}",
                         "float return, chip timing": "{:.1f}", "retention vs float in chip timing": "{:.3f}",
                         "retention (mean)": "{:.3f}", "retention (min)": "{:.3f}",
                         "energy / inference, nJ (est.)": energy, "ANN MACs, nJ (est.)": energy})


def emulator_block(trials: pd.DataFrame) -> str:
    keys = {"timing": "trained in", "sim_time": "T", "encoding": "encoding"}
    return emulator_table(trials, keys, "{:.2f}") or "No emulator scores in the exports yet."


def _share(t1: pd.DataFrame, sim_time: int, encoding: str) -> float | None:
    row = t1[(t1["T"] == sim_time) & (t1["encoding"] == encoding)]
    return None if row.empty else float(row["ours %"].iloc[0])


def _distance(t1: pd.DataFrame, sim_time: int, encoding: str) -> str:
    """How far our share is from the paper's, against the sampling noise of both (one seed per grid point on
    each side: a share of 121 points near 50% has a standard deviation of 4.5 points, the paper's of 361 2.6)."""
    row = t1[(t1["T"] == sim_time) & (t1["encoding"] == encoding)].iloc[0]
    gap = _gap(float(row["ours %"]), int(row["trials"]), float(row["paper %"]))
    return f"{'yes' if abs(gap) <= AGREE_SDS else 'no'}: {row['ours %'] - row['paper %']:+.1f} points ({gap:+.1f} SDs)"


def _verdict(ok: bool | None) -> str:
    return "not measured yet" if ok is None else ("yes" if ok else "no")


def claims_block(trials: pd.DataFrame) -> str:
    """The paper's Table 1 claims, each with what our finished trials say (or that they cannot say yet)."""
    t1 = table1(trials) if not trials.empty else pd.DataFrame(columns=["T", "encoding", "ours %"])
    rows = []
    one = {int(t): _share(t1, int(t), "one-neuron") for t in t1.loc[t1["encoding"] == "one-neuron", "T"]}
    ts = sorted(one)
    # a trend, not every step: neighbouring T differ by less than one seed's noise in the paper too (T = 8, 9)
    rising = None if len(ts) < 2 else bool(np.polyfit(ts, [one[t] for t in ts], 1)[0] > 0 and one[ts[-1]] > one[ts[0]])
    rows.append(("one-neuron: the share crossing 195 rises with T (12.46% at T = 3 to 43.49% at T = 10)",
                 ", ".join(f"T = {t}: {one[t]:.2f}%" for t in ts) or "n/a", _verdict(rising)))
    steps = {b: one[b] - one[a] for a, b in zip(ts, ts[1:]) if b == a + 1}
    jump = None if 10 not in steps or len(steps) < 7 else max(steps, key=steps.get) == 10
    rows.append(("one-neuron: the large rise comes only at T = 10 (+15.79 points from T = 9; at most +4.71 before)",
                 ", ".join(f"T = {t}: {d:+.2f}" for t, d in steps.items()) if jump is not None else "n/a",
                 _verdict(jump)))
    both = [t for t in ts if _share(t1, t, "two-neuron") is not None]
    above = None if not both else all(_share(t1, t, "two-neuron") > one[t] for t in both)
    rows.append(("two-neuron above one-neuron at every T",
                 ", ".join(f"T = {t}: {_share(t1, t, 'two-neuron'):.2f}% vs {one[t]:.2f}%" for t in both) or "n/a",
                 _verdict(above)))
    two = {t: _share(t1, t, "two-neuron") for t in sorted({3, 5, *both})}  # the paper's stated ones, and every measured T
    first, last = two.get(3), two.get(10)
    rows.append(("two-neuron: higher at T = 10 than at T = 3 (30.74% to 48.47%)",
                 "n/a" if None in (first, last) else f"T = 3: {first:.2f}%, T = 10: {last:.2f}%",
                 _verdict(None if None in (first, last) else last > first)))
    for t, ours in two.items():
        paper = paper_values.table1(t, "two-neuron")
        rows.append((f"two-neuron {paper:.2f}% at T = {t}", "n/a" if ours is None else f"{ours:.2f}%",
                     "not measured yet" if ours is None else _distance(t1, t, "two-neuron")))
    two5, one10 = _share(t1, 5, "two-neuron"), _share(t1, 10, "one-neuron")
    rows.append(("two-neuron at T = 5 above one-neuron at T = 10",
                 "n/a" if None in (two5, one10) else f"{two5:.2f}% vs {one10:.2f}%",
                 _verdict(None if None in (two5, one10) else two5 > one10)))
    for t in ts:
        paper = paper_values.table1(t, "one-neuron")
        rows.append((f"one-neuron {paper:.2f}% at T = {t}", f"{one[t]:.2f}%", _distance(t1, t, "one-neuron")))
    rows.append(_best_cell_claim(t1))
    return _md(pd.DataFrame(rows, columns=["paper's claim", "ours", "agrees"]), {})


def _best_cell_claim(t1: pd.DataFrame) -> tuple[str, str, str]:
    """The paper's best cell of Table 1 against ours (only once all sixteen planes have finished)."""
    value, t, encoding = max((v, k, e) for k, row in paper_values.TABLE1.items() for e, v in row.items())
    claim = f"the best cell of Table 1: {encoding} at T = {t} ({value:.2f}%)"
    if len(t1) < sum(len(row) for row in paper_values.TABLE1.values()):
        return claim, "n/a", "not measured yet"
    best = t1.loc[t1["ours %"].astype(float).idxmax()]
    ours = f"{best['encoding']} at T = {int(best['T'])} ({best['ours %']:.2f}%); {encoding} at T = {t}: " \
           f"{_share(t1, t, encoding):.2f}%"
    return claim, ours, _verdict(int(best["T"]) == t and best["encoding"] == encoding)


NO_TD3 = "No exported TD3 results yet."


def _mean_curve(rows: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """The seed-mean evaluation curve of `rows` over the steps every seed evaluated at."""
    curves = [stats.eval_curve(e) for e in rows["extra"]]
    curves = [(np.asarray(x), np.asarray(y)) for x, y in curves if len(x)]
    if not curves:
        return np.array([]), np.array([])
    n = min(len(x) for x, _ in curves)
    return curves[0][0][:n], np.mean([y[:n] for _, y in curves], axis=0)


def plateau_step(steps: np.ndarray, curve: np.ndarray) -> float | None:
    """The first evaluation step from which the curve stays within PLATEAU_SHARE of its total gain below its
    final level (mean of the last three evaluations); None for a curve too short to say."""
    if len(curve) < 4:
        return None
    final = float(np.mean(curve[-3:]))
    floor = final - PLATEAU_SHARE * abs(final - float(curve[0]))
    above = curve >= floor
    for k in range(len(curve)):
        if above[k:].all():
            return float(steps[k])
    return None


def td3_runs(td3: pd.DataFrame) -> pd.DataFrame:
    """Per environment and variant: seeds, steps, the 100-episode final evaluation over seeds, and where the
    curve plateaus."""
    rows = []
    for (env_id, variant), g in td3.groupby(["env_id", "variant"], sort=False):
        done = g[g["status"] == "completed"]
        steps, curve = _mean_curve(done)
        rows.append({"environment": env_id, "variant": variant, "seeds": len(g), "completed": len(done),
                     "steps per seed": done["budget"].max() if len(done) else None,
                     "final evaluation (mean)": done["metric"].mean(), "(sd over seeds)": done["metric"].std(ddof=1),
                     "best seed": done["metric"].max(), "worst seed": done["metric"].min(),
                     "plateau from step": plateau_step(steps, curve)})
    return pd.DataFrame(rows)


def td3_runs_block(exports: Exports) -> str:
    if exports.td3.empty:
        return NO_TD3
    return _md(td3_runs(exports.td3), {"seeds": "{:d}", "completed": "{:d}", "steps per seed": "{:,.0f}",
                                       "final evaluation (mean)": "{:.1f}", "(sd over seeds)": "{:.1f}",
                                       "best seed": "{:.1f}", "worst seed": "{:.1f}", "plateau from step": "{:,.0f}"})


def _p(p: float) -> str:
    """'p = 0.041', or 'p < 0.0001' below what two digits show."""
    return "p n/a" if pd.isna(p) else (f"p = {p:.2g}" if p >= 1e-4 else "p < 0.0001")


def table3_block(exports: Exports) -> str:
    """Table 3 two ways: the paper's test (training episodes paired) and the test over seeds (final evaluations)."""
    if exports.td3.empty:
        return NO_TD3
    rows = []
    for r in stats.paired_training_ttest(exports.td3):
        paper = paper_values.table3_t(r.env_id)
        rows.append((f"{r.env_id}: paper's test, training episode k of uniform vs k of random (seed means)",
                     f"{r.n_pairs} episodes", "n/a" if r.reason else f"{r.mean_a:.1f} vs {r.mean_b:.1f}",
                     r.reason or f"t = {r.t:.2f}, {_p(r.p)}", "n/a",
                     "n/a" if paper is None else f"t = {paper:.2f}, p < {paper_values.TABLE3_P_BELOW:g}"))
    for r in stats.paired_seed_test(exports.td3):
        rows.append((f"{r.env_id}: seeds paired, 100-episode final evaluation of uniform vs random",
                     f"{r.n_pairs} seeds", f"{r.mean_a:.1f} vs {r.mean_b:.1f}",
                     f"t = {r.t:.2f}, {_p(r.p)}; Wilcoxon {_p(r.wilcoxon_p)}", f"{r.d_z:+.2f}", "not reported"))
    return _md(pd.DataFrame(rows, columns=["test", "pairs", "mean return (uniform vs random)", "ours", "effect d_z",
                                           "paper"]), {})


def table4_block(exports: Exports) -> str:
    if exports.td3.empty:
        return NO_TD3
    f = stats.firing_rate_table(exports.td3)
    rows = []
    for _, r in f.iterrows():
        paper = paper_values.table4(r["env_id"]) or (None, None)
        rows.append({"environment": r["env_id"], "variant": r["variant"], "seeds": int(r["n"]),
                     "layer 1 ours %": 100 * r["l1_mean"], "layer 1 paper %": paper[0],
                     "layer 2 ours %": 100 * r["l2_mean"], "layer 2 paper %": paper[1]})
    return _md(pd.DataFrame(rows), {"seeds": "{:d}", "layer 1 ours %": "{:.2f}", "layer 1 paper %": "{:.2f}",
                                    "layer 2 ours %": "{:.2f}", "layer 2 paper %": "{:.2f}"})


def td3_emulator_block(exports: Exports) -> str:
    """The emulator's score of every spiking actor, per variant."""
    return (emulator_table(exports.td3, {"env_id": "environment", "variant": "variant"}, "{:.0f}")
            or "No emulator scores in the TD3 exports yet.")


def learning_rule(grid: pd.DataFrame, rule: pd.DataFrame) -> tuple[pd.DataFrame, dict[str, float]]:
    """The same plane trained with both learning rules: per rule its share solved, mean metric and median
    episodes to solve; and the paired count of points only one rule solved, with McNemar's exact p."""
    keys = ["alpha", "threshold", "sim_time", "encoding"]
    done = rule[rule["status"].isin(["completed", "failed"])]
    plane = done[keys].drop_duplicates()
    published = grid.merge(plane, on=keys)
    published = published[published["status"].isin(["completed", "failed"])]
    rows = []
    for name, t in (("published: a cut episode is terminal", published), ("bootstrap through the time limit", done)):
        solved = t["solved"].fillna(False).astype(bool)
        rows.append({"learning rule": name, "points": len(t), "solved": int(solved.sum()),
                     "solved %": 100.0 * solved.mean() if len(t) else np.nan, "mean metric": t["metric"].mean(),
                     "episodes to solve (median, solved points)": t.loc[solved, "episodes_to_solve"].median()})
    both = published.merge(done, on=keys, suffixes=("_pub", "_boot"))
    a = both["solved_pub"].fillna(False).astype(bool)
    b = both["solved_boot"].fillna(False).astype(bool)
    only_pub, only_boot = int((a & ~b).sum()), int((~a & b).sum())
    p = binomtest(only_pub, only_pub + only_boot).pvalue if only_pub + only_boot else 1.0
    faster = (both["episodes_to_solve_pub"] - both["episodes_to_solve_boot"])[a & b]
    return pd.DataFrame(rows), {"pairs": len(both), "both": int((a & b).sum()), "only_published": only_pub,
                                "only_bootstrap": only_boot, "mcnemar_p": float(p),
                                "both_faster_median": float(faster.median()) if len(faster) else float("nan"),
                                "both_faster_count": int((faster > 0).sum())}


def learning_rule_block(exports: Exports) -> str:
    if exports.rule.empty or exports.old.empty:
        return "No exported learning-rule slice yet."
    table, paired = learning_rule(exports.old, exports.rule)
    text = _md(table, {"points": "{:d}", "solved": "{:d}", "solved %": "{:.2f}", "mean metric": "{:.1f}",
                       "episodes to solve (median, solved points)": "{:.0f}"})
    return (f"{text}\n\nPaired over the {paired['pairs']} points: solved by both {paired['both']}, only with the "
            f"published rule {paired['only_published']}, only when bootstrapping {paired['only_bootstrap']} "
            f"(McNemar's exact test, two-sided {_p(paired['mcnemar_p'])}). Of the {paired['both']} points both "
            f"solved, bootstrapping solved {paired['both_faster_count']} sooner; median gain "
            f"{paired['both_faster_median']:.0f} episodes.")


def paired_points(a: pd.DataFrame, b: pd.DataFrame) -> dict[str, Any]:
    """Two runs of the same grid points paired by point (alpha, threshold, T, encoding; a point finished on one
    side only is left out): what each solves, what only one solves with McNemar's exact p, and the mean of the
    paired metric differences (b minus a) with its 95% interval."""
    def keyed(t: pd.DataFrame) -> pd.DataFrame:
        t = t[t["status"].isin(["completed", "failed"])]
        return t.assign(a=_lattice(t, "alpha"), t=_lattice(t, "threshold"))

    both = keyed(a).merge(keyed(b), on=["a", "t", "sim_time", "encoding"], suffixes=("_a", "_b"))
    in_a, in_b = both["solved_a"].fillna(False).astype(bool), both["solved_b"].fillna(False).astype(bool)
    only_a, only_b = int((in_a & ~in_b).sum()), int((~in_a & in_b).sum())
    diff = (both["metric_b"] - both["metric_a"]).dropna()
    half = 1.96 * diff.std(ddof=1) / len(diff) ** 0.5 if len(diff) > 1 else float("nan")
    return {"pairs": len(both), "planes": both.groupby(["sim_time", "encoding"]).size().to_dict(),
            "solved_a": int(in_a.sum()), "solved_b": int(in_b.sum()), "only_a": only_a, "only_b": only_b,
            "mcnemar_p": float(binomtest(only_a, only_a + only_b).pvalue) if only_a + only_b else 1.0,
            "diff_mean": float(diff.mean()) if len(diff) else float("nan"), "diff_half": float(half),
            "diff_sd": float(diff.std(ddof=1)) if len(diff) > 1 else float("nan"),
            "rows": both[["alpha_a", "threshold_a", "sim_time", "encoding", "metric_a", "metric_b", "solved_a",
                          "solved_b"]].rename(columns={"alpha_a": "alpha", "threshold_a": "threshold"})}


def interval_text(r: dict[str, Any]) -> str:
    """A paired_points result's mean metric difference and its 95% interval, as the document writes it."""
    return (f"{r['diff_mean']:+.1f} [{r['diff_mean'] - r['diff_half']:+.1f}, "
            f"{r['diff_mean'] + r['diff_half']:+.1f}]")


def old_vs_new_block(exports: Exports) -> str:
    if exports.old.empty or exports.grid.empty:
        return "No pair of exports to compare yet."
    r = paired_points(exports.old, exports.grid)
    if not r["pairs"]:
        return "No point of the torch path's exports has finished on today's path yet."
    return paired_text(r, "on the torch path", "on the native path", "native minus torch",
                       sd_note=", one seed per point on each side")


def paired_text(r: dict[str, Any], a: str, b: str, difference: str, note: str = "", sd_note: str = "") -> str:
    """A paired_points result as the document writes it: the pairs per plane (then `note`), what `a` and `b`
    (each "by ..." or "on ...") solve, McNemar's p, and the metric's `difference` with its interval."""
    planes = "; ".join(f"T = {t} {e}: {n}" for (t, e), n in r["planes"].items())
    return (f"{r['pairs']} points finished in both ({planes}){note}. Solved {a} {r['solved_a']}, {b} {r['solved_b']}; "
            f"only {a} {r['only_a']}, only {b} {r['only_b']} (McNemar's exact test, two-sided "
            f"{_p(r['mcnemar_p'])}). Metric, {difference}: {interval_text(r)} (mean and 95% interval over the points; "
            f"the paired differences' standard deviation is {r['diff_sd']:.1f}{sd_note}).")


def other_processor_block(exports: Exports) -> str:
    if exports.fine.empty or exports.grid.empty:
        return "No pair of exports to compare yet."
    second = coarse(exports.fine[exports.fine["sweep"] == FINE_REST_SWEEP])
    r = paired_points(exports.grid, second)
    if not r["pairs"]:
        return "No 0.1-step point of the second run at step 0.05 has finished yet."
    same = int((r["rows"]["metric_a"] == r["rows"]["metric_b"]).sum())
    return paired_text(r, "by the 11 x 11 run", "by the step-0.05 run", "step-0.05 run minus 11 x 11 run",
                       note=f"; the same metric to the last digit at {same} of them")


def start_state(exports: Exports) -> pd.DataFrame:
    """Per plane of the start-state slice (one fixed start per member, as the published code resets): its share
    solved beside the same points with a new start every episode (the torch-path run it shares its code with)
    and the paper's, the paired counts with McNemar's exact p, and the mean metric of each."""
    rows = []
    for (sim_time, encoding), fixed in exports.fixed_start.groupby(["sim_time", "encoding"]):
        r = paired_points(exports.old, fixed) if not exports.old.empty else {"pairs": 0}
        if not r["pairs"]:
            continue
        n = r["pairs"]
        rows.append({"T": int(sim_time), "encoding": encoding, "points": n,
                     "solved, new start every episode": r["solved_a"], "solved, one fixed start": r["solved_b"],
                     "change (points)": 100.0 * (r["solved_b"] - r["solved_a"]) / n,
                     "paper %": paper_values.table1(sim_time, encoding), "only new start": r["only_a"],
                     "only fixed start": r["only_b"], "McNemar p": r["mcnemar_p"],
                     "mean metric, new start": float(r["rows"]["metric_a"].mean()),
                     "mean metric, fixed start": float(r["rows"]["metric_b"].mean())})
    return pd.DataFrame(rows)


def start_state_block(exports: Exports) -> str:
    table = start_state(exports) if not exports.fixed_start.empty else pd.DataFrame()
    if table.empty:
        return "No exported start-state slice yet."
    return _md(table, {"points": "{:d}", "solved, new start every episode": "{:d}", "solved, one fixed start": "{:d}",
                       "change (points)": "{:+.1f}", "paper %": "{:.2f}", "only new start": "{:d}",
                       "only fixed start": "{:d}", "McNemar p": "{:.2g}", "mean metric, new start": "{:.1f}",
                       "mean metric, fixed start": "{:.1f}"})


def _ours_beside_published(exports: Exports) -> pd.DataFrame:
    """Our trials at every point we trained: the plane at step 0.05 where it has the plane, else the 11 x 11 grid."""
    fine_planes = set(zip(exports.fine["sim_time"], exports.fine["encoding"])) if not exports.fine.empty else set()
    grid = exports.grid
    rest = grid[[p not in fine_planes for p in zip(grid["sim_time"], grid["encoding"])]] if not grid.empty else grid
    parts = [t for t in (exports.fine, rest) if not t.empty]
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()


def published_code(exports: Exports) -> pd.DataFrame:
    """Per (T, encoding) plane the published code ran on: its share solved over the points it finished beside
    ours on the same points (the plane at step 0.05 where it has the plane, else the 11 x 11 grid) and the
    paper's, the paired counts with McNemar's exact p, and the paired metric difference, ours minus published."""
    ours = _ours_beside_published(exports)
    rows = []
    for (sim_time, encoding), theirs in exports.published.groupby(["sim_time", "encoding"]):
        r = paired_points(theirs, ours) if not ours.empty else {"pairs": 0}
        if not r["pairs"]:
            continue
        n, paper = r["pairs"], paper_values.table1(sim_time, encoding)
        published = 100.0 * r["solved_a"] / n
        done = theirs[theirs["status"] == "completed"]
        # the figure the paper counted: the published code's own best average, which also averages the
        # first 99 partial windows (ours, from the same returns, starts at the first whole one)
        own = sum(float(e.get("published_best_average", float("nan"))) >= paper_values.TABLE1_THRESHOLD
                  for e in done["extra"])
        rows.append({"T": int(sim_time), "encoding": encoding, "points finished": n,
                     "of planned": int(len(theirs)), "published solved": r["solved_a"],
                     "by its own figure": int(own), "published %": published,
                     "ours solved": r["solved_b"], "ours %": 100.0 * r["solved_b"] / n, "paper %": paper,
                     "published vs paper (SDs)": _gap(published, n, paper), "only published": r["only_a"],
                     "only ours": r["only_b"], "McNemar p": r["mcnemar_p"],
                     "metric, ours minus published": interval_text(r)})
    return pd.DataFrame(rows)


def published_code_block(exports: Exports) -> str:
    table = published_code(exports) if not exports.published.empty else pd.DataFrame()
    if table.empty:
        return "No point of the published code's run has finished yet."
    return _md(table, {"points finished": "{:d}", "of planned": "{:d}", "published solved": "{:d}",
                       "by its own figure": "{:d}", "published %": "{:.1f}",
                       "ours solved": "{:d}", "ours %": "{:.1f}", "paper %": "{:.2f}",
                       "published vs paper (SDs)": "{:+.1f}", "only published": "{:d}", "only ours": "{:d}",
                       "McNemar p": "{:.2g}"})


def _on_grid(block: Callable[[pd.DataFrame], str]) -> Callable[[Exports], str]:
    return lambda exports: block(exports.grid)


BLOCKS: dict[str, Callable[[Exports], str]] = {
    "grid-progress": _on_grid(progress_block), "table1": lambda exports: table1_block(exports.grid, exports.fine),
    "claims": _on_grid(claims_block),
    "emulator": _on_grid(emulator_block), "td3-runs": td3_runs_block, "table3": table3_block,
    "table4": table4_block, "td3-emulator": td3_emulator_block, "learning-rule": learning_rule_block,
    "fine-plane": fine_plane_block, "candidate-fit": candidate_fit_block, "fine-edges": fine_edges_block,
    "encoding-gain": encoding_gain_block, "old-vs-new": old_vs_new_block,
    "other-processor": other_processor_block,
    "published-code": published_code_block, "start-state": start_state_block,
}


def fill(document: str, exports: Exports) -> str:
    """The document with every generated block recomputed from the exports."""
    def replace(match: re.Match[str]) -> str:
        name = match.group(1)
        if name not in BLOCKS:
            raise ValueError(f"unknown generated block {name!r}")
        return f"<!-- generated: {name} -->\n{BLOCKS[name](exports)}\n<!-- end: {name} -->"

    return re.sub(r"<!-- generated: ([\w-]+) -->\n.*?<!-- end: \1 -->", replace, document, flags=re.S)


def figures(exports: Exports, folder: Path, browser: str | None = None) -> list[Path]:
    """Fig. 3 (surfaces per T), Fig. 4, Table 1 against the paper and Fig. 5, as PNG files made by snnsweep's
    own figures."""
    # plotly and the figure modules on first use: `--check` renders no figure
    from snnsweep.dashboards.grid import mean_reward_vs_sim_time, paired_metric_figure, reward_surfaces
    from snnsweep.dashboards.images import write_figure
    from snnsweep.dashboards.table1 import table1_vs_paper_figure
    from snnsweep.dashboards.td3 import best_raster_figure, learning_curves, training_curves

    folder.mkdir(parents=True, exist_ok=True)
    made = []
    wanted = {}
    trials = exports.grid
    if not trials.empty:
        whole = whole_planes(trials)
        wanted = {"fig4-mean-reward.png": mean_reward_vs_sim_time(whole),
                  "table1-vs-paper.png": table1_vs_paper_figure(whole)}
        started = trials[trials["status"].isin(["completed", "failed"])]
        for t in sorted(started["sim_time"].dropna().unique()):  # a surface shows a plane in progress too
            wanted[f"fig3-surfaces-T{int(t)}.png"] = reward_surfaces(trials[trials["sim_time"] == t],
                                                                     solved_level=paper_values.TABLE1_THRESHOLD)
    for (t, encoding), theirs in exports.published.groupby(["sim_time", "encoding"]) if not exports.published.empty else []:
        r = paired_points(theirs, _ours_beside_published(exports))
        wanted[f"published-vs-ours-T{int(t)}-{encoding}.png"] = paired_metric_figure(
            r["rows"], "the published code", "snnsweep",
            f"T = {int(t)} {encoding}: each grid point trained by the published code and by snnsweep",
            paper_values.TABLE1_THRESHOLD) if r["pairs"] else None
    for env in sorted(exports.td3["env_id"].dropna().unique()) if not exports.td3.empty else []:
        wanted[f"fig5-{env}.png"] = learning_curves(exports.td3, env)
        wanted[f"training-{env}.png"] = training_curves(exports.td3, env)
        for variant in ("snn-uniform", "snn-random"):  # Fig. 6: the best seed's first final-evaluation episode
            wanted[f"fig6-{env}-{variant}.png"] = best_raster_figure(exports.td3, env, variant,
                                                                     lambda row: exports.td3_rasters.get(row["key"]))
    for name, fig in wanted.items():
        if fig is not None:
            made.append(write_figure(fig, folder / name, browser=browser))
    return made


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="only compare the document with what the exports give")
    ap.add_argument("--no-figures", action="store_true", help="leave the PNG files alone")
    ap.add_argument("--browser", help="Chromium for the figures (default: chromium on PATH)")
    args = ap.parse_args(argv)
    exports = load_exports()
    document = DOC.read_text()
    updated = fill(document, exports)
    if args.check:
        if updated != document:
            print(f"{DOC} differs from what the exports in {EXPORTS} give: run python -m snnsweep.reproduction",
                  file=sys.stderr)
            return 1
        return 0
    DOC.write_text(updated)
    if not args.no_figures:
        for path in figures(exports, EXPORTS / "figures", args.browser):
            print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
