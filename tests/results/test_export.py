"""Exports: a sweep written to one .csv.gz reads back as the same frame load_trials gives, and bad files are one line."""
from __future__ import annotations

import gzip
from pathlib import Path

import pandas as pd
import pytest

from snnsweep.errors import UserError
from snnsweep.results import load_trials
from snnsweep.results.export import DROPPED, export_sweep, load_export, read_export
from support.cli import run_cli
from support.dashboards_data import GRID, TD3, TD3_SEEDS, shared_database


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


def td3_database(tmp_path: Path) -> str:
    """A TD3 sweep with spike rasters in a database of its own under tmp_path (a test here changes and deletes them)."""
    from snnsweep.results import connect
    from support.dashboards_data import build_td3

    url = f"sqlite:///{tmp_path / 'results.db'}"
    engine = connect(url)
    build_td3(engine, tmp_path / "checkpoints")
    engine.dispose()
    return url


def test_export_carries_each_raster_checked_against_its_recorded_hash(tmp_path, capsys):
    """The rasters travel in the export byte for byte; one changed or missing since it was recorded is left out
    with a notice (the results still export), and Fig. 6 drawn from the export is the database's."""
    from snnsweep.dashboards import site, td3
    from snnsweep.results.export import export_artifacts
    from support.dashboards_data import sql

    url = td3_database(tmp_path)
    stored = sql(url, "SELECT t.key, a.path FROM snn_artifacts a JOIN snn_trials t ON t.id = a.trial_id "
                      "WHERE a.name = 'raster.npz' ORDER BY t.id")
    assert len(stored) == 2 * len(TD3_SEEDS)  # every spiking member's
    exported = export_artifacts(export_sweep(url, TD3, tmp_path / "a.csv.gz"))
    assert {k: f["raster.npz"] for k, f in exported.items()} == {r.key: open(r.path, "rb").read() for r in stored}

    live = load_trials(url, TD3)
    best = live[live["variant"] == "snn-uniform"].sort_values("metric").iloc[-1]
    from_db = td3.best_raster_figure(live, best["env_id"], "snn-uniform", site._raster_locator(url, TD3))
    frame = load_export(tmp_path / "a.csv.gz")
    from_export = td3.best_raster_figure(frame, best["env_id"], "snn-uniform",
                                         lambda row: exported.get(row["key"], {}).get("raster.npz"))
    assert [t.source for t in from_export.data] == [t.source for t in from_db.data]
    assert from_export.layout.title.text == from_db.layout.title.text

    changed, missing = stored[0], stored[1]
    with open(changed.path, "ab") as f:
        f.write(b"\0")
    Path(missing.path).unlink()
    capsys.readouterr()
    exported = export_artifacts(export_sweep(url, TD3, tmp_path / "b.csv.gz"))
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and "does not match its recorded sha256" in err[0] and "is missing" in err[1], err
    assert set(exported) == {r.key for r in stored[2:]}
    assert len(load_export(tmp_path / "b.csv.gz")) == len(live)  # every result still exported


def test_export_leaves_out_the_artifacts_named(tmp_path):
    """--leave-out drops those files and nothing else (the results are the full export's); a name no trial
    recorded is one error line and no file, since a misspelt name would export the very files meant to stay out."""
    from snnsweep.results.export import export_artifacts

    url = td3_database(tmp_path)
    full = export_sweep(url, TD3, tmp_path / "full.csv.gz")
    assert len(export_artifacts(full)) == 2 * len(TD3_SEEDS)
    out = tmp_path / "lean.csv.gz"
    proc = run_cli("export", TD3, "--db", url, "--out", str(out), "--leave-out", "raster.npz")
    assert proc.returncode == 0, proc.stderr
    assert export_artifacts(out) == {}
    assert out.stat().st_size < full.stat().st_size
    pd.testing.assert_frame_equal(load_export(out), load_export(full), check_exact=True)

    bad = tmp_path / "bad.csv.gz"
    proc = run_cli("export", TD3, "--db", url, "--out", str(bad), "--leave-out", "raster.npy")
    line = proc.stderr.strip()
    assert proc.returncode == 2 and len(line.splitlines()) == 1, proc.stderr
    assert "no artifact named 'raster.npy'" in line and "(it has: raster.npz)" in line
    assert not bad.exists()
