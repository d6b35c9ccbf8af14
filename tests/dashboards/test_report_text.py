"""`snnsweep results` read by a script: full-width plain columns when stdout is not a terminal, and
--format csv / json with the same numbers as the results frames."""
from __future__ import annotations

import io
import json
import subprocess

import pandas as pd
import pytest

import support.dashboards_data as data
from snnsweep import results
from snnsweep.dashboards import text
from support.cli import run_cli


def run_results(db: str, sweep: str, *args: str) -> subprocess.CompletedProcess:
    """The console entry point with stdout a pipe, as a script or `> file` sees it."""
    return run_cli("results", sweep, "--db", db, *args, timeout=120)


def test_piped_table_keeps_every_column_name_and_value_whole(db):
    out = run_results(db, data.GRID, "--top", "5")
    assert out.returncode == 0, out.stderr
    assert "…" not in out.stdout  # a terminal-width table cut "trial_id" to "tri…"
    best = text.percent_rates(results.best_configurations(results.load_trials(db, data.GRID), 5))
    lines = out.stdout.splitlines()
    head = next(i for i, line in enumerate(lines) if line.startswith("trial_id"))
    assert lines[head].split() == list(best.columns)
    for line, (_, row) in zip(lines[head + 2:head + 7], best.iterrows()):
        cells = line.split()
        assert int(cells[0]) == row["trial_id"]
        assert cells[list(best.columns).index("metric")] == f"{row['metric']:.2f}"  # two decimals, every value
        rate = cells[list(best.columns).index("firing_rate_l1_pct")]
        assert rate == f"{row['firing_rate_l1_pct']:.2f}" and float(rate) > 1  # percent, as on the pages
    # summaries first: `results | head` starts with Table 1, the long table comes last
    assert lines.index(next(x for x in lines if "Table 1" in x)) < head and "percent_solved" in out.stdout


def test_csv_format_is_one_table_a_program_reads_as_it_is(db):
    out = run_results(db, data.GRID, "--format", "csv", "--top", "4")
    assert out.returncode == 0, out.stderr
    assert "#" not in out.stdout and "\n\n" not in out.stdout  # no comment lines, no second table
    trials = results.load_trials(db, data.GRID)
    best = pd.read_csv(io.StringIO(out.stdout))
    want = results.best_configurations(trials, 4)
    assert best["trial_id"].tolist() == want["trial_id"].tolist()
    assert best["metric"].tolist() == pytest.approx(want["metric"].tolist())
    assert best["firing_rate_l1_pct"].tolist() == pytest.approx((100 * want["firing_rate_l1"]).tolist())
    out = run_results(db, data.GRID, "--format", "csv", "--table", "crossings")
    assert out.returncode == 0, out.stderr
    crossings = pd.read_csv(io.StringIO(out.stdout))
    assert crossings["solved"].tolist() == results.crossing_counts(trials)["solved"].tolist()
    out = run_results(db, data.GRID, "--format", "csv", "--table", "variants")
    assert out.returncode == 2 and out.stdout == ""
    assert out.stderr.strip().splitlines() == [
        "error: no table 'variants' for this sweep; its tables: crossings, emulator, best"]


def test_piped_sweeps_is_plain_columns_with_every_name_whole(db):
    out = run_cli("sweeps", "--db", db, timeout=120)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0].split() == text.SWEEP_COLUMNS and set(lines[1]) <= {"-", " "}
    assert not set("│┃┏━…") & set(out.stdout)  # no box, nothing cut
    names = [line.split()[0] for line in lines[2:]]
    assert sorted(names) == sorted(results.load_sweeps(db)["sweep"])
    for fmt, read in (("csv", lambda s: pd.read_csv(io.StringIO(s))),
                      ("json", lambda s: pd.DataFrame(json.loads(s)["tables"]["sweeps"]["rows"]))):
        out = run_cli("sweeps", "--db", db, "--format", fmt, timeout=120)
        assert out.returncode == 0, out.stderr
        frame = read(out.stdout)
        assert sorted(frame["sweep"]) == sorted(names) and list(frame.columns) == text.SWEEP_COLUMNS


def test_json_format_holds_every_table(db):
    out = run_results(db, data.TD3, "--format", "json")
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    assert doc["summary"].startswith(f"sweep {data.TD3}: 9 trials")
    variants = {r["variant"]: r for r in doc["tables"]["variants"]["rows"]}
    want = results.variant_summary(results.load_trials(db, data.TD3)).set_index("variant")
    for v, r in variants.items():
        assert r["seeds"] == want.loc[v, "seeds"] and r["metric_mean"] == pytest.approx(want.loc[v, "metric_mean"])


def test_unknown_format_is_one_line_and_exit_2(db):
    out = run_results(db, data.GRID, "--format", "xml")
    assert out.returncode == 2 and out.stdout == ""
    assert out.stderr.strip().splitlines() == ["error: unknown --format 'xml'; expected one of table, csv, json"]


def test_terminal_gets_the_boxed_table():
    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    frame = pd.DataFrame({"trial_id": [1, 2], "metric": [199.5, 12.25]})
    stream = Tty()
    text.write("sweep x: 2 trials", [text.ResultTable("best", "best configurations", frame)], "table", stream,
               terminal=True)
    assert "┃" in stream.getvalue() or "│" in stream.getvalue()
    plain = io.StringIO()
    text.write("sweep x: 2 trials", [text.ResultTable("best", "best configurations", frame)], "table", plain,
               terminal=False)
    assert plain.getvalue().splitlines()[3:] == ["trial_id  metric", "--------  ------", "       1  199.50",
                                                 "       2   12.25"]
