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
from pathlib import Path
from typing import Callable

import pandas as pd

from snnsweep.dashboards import paper_values
from snnsweep.results import crossing_counts, emulator_summary
from snnsweep.results.export import load_export

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "REPRODUCTION.md"
EXPORTS = ROOT / "docs" / "reproduction"
# the standard deviation, in points, of the share of 121 independent grid points that cross 195 when
# the true share is 50% (binomial; smaller away from 50%): a difference within two of these is noise
SHARE_SD_POINTS = 100 * (0.25 / 121) ** 0.5
GRID_PREFIX = "cartpole-grid-reproduce"  # both halves of the grid: -reproduce (T = 3, 5), -reproduce-long (T = 7, 10)


def load_grid(folder: Path = EXPORTS) -> pd.DataFrame:
    """Every trial of the exported CartPole reproduction sweeps, one frame."""
    files = sorted(folder.glob(f"{GRID_PREFIX}*.csv.gz"))
    if not files:
        return pd.DataFrame()
    return pd.concat([load_export(f) for f in files], ignore_index=True)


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


def table1(trials: pd.DataFrame) -> pd.DataFrame:
    """Table 1: per simulation time and encoding, the share of the plane that crossed 195, beside the paper's."""
    finished = trials[trials["status"].isin(["completed", "failed"])]
    counts = crossing_counts(finished)
    counts["paper %"] = [paper_values.table1(t, e) for t, e in zip(counts["sim_time"], counts["encoding"])]
    counts["difference (points)"] = counts["percent_solved"] - counts["paper %"]
    return counts.rename(columns={"sim_time": "T", "trials": "trials", "solved": "solved",
                                  "percent_solved": "ours %", "mean_metric": "mean metric (Fig. 4)"})[
        ["T", "encoding", "trials", "solved", "ours %", "paper %", "difference (points)", "mean metric (Fig. 4)"]]


def table1_block(trials: pd.DataFrame) -> str:
    if trials.empty:
        return "No exported CartPole results yet."
    t = table1(trials)
    return _md(t, {"trials": "{:d}", "solved": "{:d}", "ours %": "{:.2f}", "paper %": "{:.2f}",
                   "difference (points)": "{:+.2f}", "mean metric (Fig. 4)": "{:.1f}"})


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


def emulator_block(trials: pd.DataFrame) -> str:
    summary = emulator_summary(trials) if not trials.empty else pd.DataFrame()
    if summary.empty:
        return "No emulator scores in the exports yet."
    summary = summary.rename(columns={"sim_time": "T", "scored": "models", "float_return": "float return",
                                      "emulated_return": "emulated return", "retention_mean": "retention (mean)",
                                      "retention_min": "retention (min)", "energy_nj_est": "energy / inference, nJ (est.)",
                                      "ann_energy_nj_est": "ANN MACs, nJ (est.)"})
    return _md(summary, {"models": "{:d}", "float return": "{:.1f}", "emulated return": "{:.1f}",
                         "retention (mean)": "{:.3f}", "retention (min)": "{:.3f}",
                         "energy / inference, nJ (est.)": "{:.2f}", "ANN MACs, nJ (est.)": "{:.2f}"})


def _share(t1: pd.DataFrame, sim_time: int, encoding: str) -> float | None:
    row = t1[(t1["T"] == sim_time) & (t1["encoding"] == encoding)]
    return None if row.empty else float(row["ours %"].iloc[0])


def _distance(ours: float, paper: float) -> str:
    """How far our share is from the paper's, against the sampling noise of one seed per grid point:
    a binomial share of n = 121 points has a standard deviation of about 4.5 points near 50%."""
    d = ours - paper
    return f"{'yes' if abs(d) <= 2 * SHARE_SD_POINTS else 'no'}: {d:+.1f} points"


def _verdict(ok: bool | None) -> str:
    return "not measured yet" if ok is None else ("yes" if ok else "no")


def claims_block(trials: pd.DataFrame) -> str:
    """The paper's Table 1 claims, each with what our finished trials say (or that they cannot say yet)."""
    t1 = table1(trials) if not trials.empty else pd.DataFrame(columns=["T", "encoding", "ours %"])
    rows = []
    one = {int(t): _share(t1, int(t), "one-neuron") for t in t1.loc[t1["encoding"] == "one-neuron", "T"]}
    ts = sorted(one)
    rising = None if len(ts) < 2 else all(one[a] < one[b] for a, b in zip(ts, ts[1:]))
    rows.append(("one-neuron: the share crossing 195 rises with T (12.46% at T = 3 to 43.49% at T = 10)",
                 ", ".join(f"T = {t}: {one[t]:.2f}%" for t in ts) or "n/a", _verdict(rising)))
    both = [t for t in ts if _share(t1, t, "two-neuron") is not None]
    above = None if not both else all(_share(t1, t, "two-neuron") > one[t] for t in both)
    rows.append(("two-neuron above one-neuron at every T",
                 ", ".join(f"T = {t}: {_share(t1, t, 'two-neuron'):.2f}% vs {one[t]:.2f}%" for t in both) or "n/a",
                 _verdict(above)))
    for t, paper in ((3, 30.74), (5, 48.19)):
        ours = _share(t1, t, "two-neuron")
        rows.append((f"two-neuron {paper:.2f}% at T = {t}", "n/a" if ours is None else f"{ours:.2f}%",
                     "not measured yet" if ours is None else _distance(ours, paper)))
    two5, one10 = _share(t1, 5, "two-neuron"), _share(t1, 10, "one-neuron")
    rows.append(("two-neuron at T = 5 above one-neuron at T = 10",
                 "n/a" if None in (two5, one10) else f"{two5:.2f}% vs {one10:.2f}%",
                 _verdict(None if None in (two5, one10) else two5 > one10)))
    for t in ts:
        paper = paper_values.table1(t, "one-neuron")
        rows.append((f"one-neuron {paper:.2f}% at T = {t}", f"{one[t]:.2f}%", _distance(one[t], paper)))
    return _md(pd.DataFrame(rows, columns=["paper's claim", "ours", "agrees"]), {})


BLOCKS: dict[str, Callable[[pd.DataFrame], str]] = {
    "grid-progress": progress_block, "table1": table1_block, "claims": claims_block, "emulator": emulator_block,
}


def fill(document: str, trials: pd.DataFrame) -> str:
    """The document with every generated block recomputed from `trials`."""
    def replace(match: re.Match[str]) -> str:
        name = match.group(1)
        if name not in BLOCKS:
            raise ValueError(f"unknown generated block {name!r}")
        return f"<!-- generated: {name} -->\n{BLOCKS[name](trials)}\n<!-- end: {name} -->"

    return re.sub(r"<!-- generated: ([\w-]+) -->\n.*?<!-- end: \1 -->", replace, document, flags=re.S)


def figures(trials: pd.DataFrame, folder: Path, browser: str | None = None) -> list[Path]:
    """Fig. 3 (surfaces per T), Fig. 4 and Table 1 against the paper, as PNG files made by snnsweep's own figures."""
    from snnsweep.dashboards.grid import mean_reward_vs_sim_time, reward_surfaces
    from snnsweep.dashboards.images import write_figure
    from snnsweep.dashboards.study import table1_vs_paper_figure

    folder.mkdir(parents=True, exist_ok=True)
    made = []
    wanted = {"fig4-mean-reward.png": mean_reward_vs_sim_time(trials),
              "table1-vs-paper.png": table1_vs_paper_figure(trials)}
    for t in sorted(trials["sim_time"].dropna().unique()):
        wanted[f"fig3-surfaces-T{int(t)}.png"] = reward_surfaces(trials[trials["sim_time"] == t],
                                                                 solved_level=paper_values.TABLE1_THRESHOLD)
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
    trials = load_grid()
    document = DOC.read_text()
    updated = fill(document, trials)
    if args.check:
        if updated != document:
            print(f"{DOC} differs from what the exports in {EXPORTS} give: run python -m snnsweep.reproduction",
                  file=sys.stderr)
            return 1
        return 0
    DOC.write_text(updated)
    if not args.no_figures and not trials.empty:
        for path in figures(trials, EXPORTS / "figures", args.browser):
            print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
