"""Exports: a sweep written to one .csv.gz reads back as the same frame load_trials gives, and bad files are one line."""
from __future__ import annotations

import gzip

import pandas as pd
import pytest

from snnsweep.errors import UserError
from snnsweep.results import load_trials
from snnsweep.results.export import DROPPED, export_sweep, load_export, read_export
from support.cli import run_cli
from support.dashboards_data import GRID, TD3, shared_database


@pytest.fixture(scope="module")
def db(tmp_path_factory):
    return shared_database(tmp_path_factory)


def assert_same_trials(exported: pd.DataFrame, live: pd.DataFrame) -> None:
    assert list(exported.columns) == list(live.columns)
    assert exported[list(DROPPED)].isna().all().all()
    kept = [c for c in live.columns if c not in DROPPED]
    pd.testing.assert_frame_equal(exported[kept], live[kept], check_exact=True)


@pytest.mark.parametrize("sweep", [GRID, TD3])
def test_export_reads_back_as_the_database_does(db, tmp_path, sweep):
    path = export_sweep(db, sweep, tmp_path / f"{sweep}.csv.gz")
    record, exported = read_export(path)
    live = load_trials(db, sweep)
    assert record["name"] == sweep and record["n_trials"] == len(live) and record["spec_json"] is not None
    assert_same_trials(exported, live)
    assert any(len(r) > 0 for r in exported["returns"])  # the learning curves travel
    assert sum(1 for e in exported["emulator"] if e) == sum(1 for e in live["emulator"] if e)


def test_export_is_byte_stable(db, tmp_path):
    a = export_sweep(db, GRID, tmp_path / "a.csv.gz").read_bytes()
    b = export_sweep(db, GRID, tmp_path / "b.csv.gz").read_bytes()
    assert a == b  # a re-export of unchanged results changes nothing in the repository


def test_bad_export_files_are_one_line(tmp_path):
    with pytest.raises(UserError, match="no export file"):
        load_export(tmp_path / "missing.csv.gz")
    (tmp_path / "junk.csv.gz").write_bytes(b"not gzip")
    with pytest.raises(UserError, match="not a snnsweep export"):
        load_export(tmp_path / "junk.csv.gz")
    (tmp_path / "plain.csv.gz").write_bytes(gzip.compress(b"a,b\n1,2\n"))
    with pytest.raises(UserError, match="no header line"):
        load_export(tmp_path / "plain.csv.gz")
    with pytest.raises(UserError, match="must end in .csv.gz"):
        export_sweep("sqlite:///unused.db", GRID, tmp_path / "x.csv")


def test_export_command(db, tmp_path):
    out = tmp_path / "grid.csv.gz"
    proc = run_cli("export", GRID, "--db", db, "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert len(load_export(out)) == len(load_trials(db, GRID))
    proc = run_cli("export", "no-such-sweep", "--db", db, "--out", str(tmp_path / "n.csv.gz"))
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1 and "no-such-sweep" in proc.stderr
    assert not (tmp_path / "n.csv.gz").exists()
