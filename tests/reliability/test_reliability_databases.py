"""Databases that are not (or not wholly) ours: a 0-byte file, /dev/null and another program's SQLite file
are one line for every command that reads, `grid` refuses to write into another program's database (and
leaves it as it was), and malformed JSON in a stored row is one warning naming the row and the column
while the rest reads on. Through the console entry point, on real SQLite files."""
from __future__ import annotations

import hashlib
import sqlite3
from pathlib import Path

import pytest

from snnsweep.results import connect, load_export, load_trials
from support.cli import only_line, run_cli, run_cli_main
from support.reliability_data import BIG, big_grid_db

pytestmark = pytest.mark.timeout(300)

READERS = {  # every command that only reads a database, with the words of its one line
    "sweeps": ["sweeps"], "results": ["results", "x"], "report": ["report", "x", "--out", "{tmp}/dash"],
    "export": ["export", "x", "--out", "{tmp}/x.csv.gz"], "resume": ["resume", "x", "--storage", "{tmp}/st",
                                                                      "--dashboards", "{tmp}/d"],
    "query": ["query", "SELECT 1"],
}


def _foreign(path: Path) -> Path:
    """Another program's SQLite file: a table and a row, in the default (rollback) journal mode."""
    with sqlite3.connect(path) as conn:
        conn.execute("CREATE TABLE contacts (name TEXT)")
        conn.execute("INSERT INTO contacts VALUES ('ada')")
    return path


def _database(kind: str, tmp_path: Path) -> tuple[str, str]:
    """(the --db value, the words its one line must hold)."""
    if kind == "empty":
        (tmp_path / "empty.db").write_bytes(b"")
        return str(tmp_path / "empty.db"), "holds no snnsweep results (an empty database"
    if kind == "dev-null":
        return "/dev/null", "'/dev/null' is not a regular file"
    return str(_foreign(tmp_path / "other.db")), "is not a snnsweep results database (it holds other tables: 'contacts')"


@pytest.mark.parametrize("kind", ["empty", "dev-null", "foreign"])
@pytest.mark.parametrize("command", list(READERS))
def test_a_database_that_is_not_ours_is_one_line_for_every_reader(kind, command, tmp_path, capsys) -> None:
    db, words = _database(kind, tmp_path)
    before = {p: p.read_bytes() for p in tmp_path.iterdir()}
    argv = [a.format(tmp=tmp_path) for a in READERS[command]]
    code, err = run_cli_main([*argv, "--db", db], capsys)
    assert code == 2 and words in only_line(err), err
    assert {p: p.read_bytes() for p in tmp_path.iterdir()} == before  # nothing written, the file untouched


def test_grid_refuses_another_programs_database_and_leaves_it_as_it_was(tmp_path, capsys) -> None:
    db = _foreign(tmp_path / "other.db")
    before = db.read_bytes()
    code, err = run_cli_main(["grid", "cartpole", "--preset", "smoke", "--executor", "inline", "--db", str(db),
                               "--storage", str(tmp_path / "st"), "--dashboards", str(tmp_path / "d")], capsys)
    assert code == 2 and "is not a snnsweep results database" in only_line(err), err
    assert db.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["other.db"]
    with sqlite3.connect(db) as conn:  # not switched to WAL, no snn_ table
        assert conn.execute("PRAGMA journal_mode").fetchone() == ("delete",)
        assert [r[0] for r in conn.execute("SELECT name FROM sqlite_master")] == ["contacts"]


def test_an_empty_file_is_a_new_database_for_a_command_that_creates(tmp_path) -> None:
    path = tmp_path / "new.db"
    path.write_bytes(b"")
    connect(str(path)).dispose()  # what grid, td3 and optuna open their database with
    with sqlite3.connect(path) as conn:
        assert {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")} >= {
            "snn_meta", "snn_sweeps", "snn_trials"}


BROKEN = {  # (table, column, row id) -> the text written over the stored JSON
    ("snn_trials", "returns", 3): "[9.0, 10.0",
    ("snn_trials", "extra", 5): "{'single': 'quotes'}",
    ("snn_trials", "firing_rates", 7): "nope",
    ("snn_trials", "settings", 9): "{",
    ("snn_sweeps", "spec_json", 1): '{"name":',
}


@pytest.mark.slow
def test_malformed_json_in_stored_rows_is_one_line_per_cell_and_the_rest_reads(tmp_path) -> None:
    db = big_grid_db(str(tmp_path / "r.db"), episodes=110, side=3)
    good = load_trials(db, BIG).set_index("trial_id")
    with sqlite3.connect(db) as conn:
        for (table, column, row), text in BROKEN.items():
            assert conn.execute(f"UPDATE {table} SET {column} = ? WHERE id = ?", (text, row)).rowcount == 1
    expected = {f"warning: trial {row}: its {column} column holds malformed JSON" for (t, column, row) in BROKEN
                if t == "snn_trials"}
    for argv in (["results", BIG], ["export", BIG, "--out", str(tmp_path / "x.csv.gz")],
                 ["report", BIG, "--out", str(tmp_path / "dash")], ["sweeps"]):
        out = run_cli(*argv, "--db", db, timeout=240)
        assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr[-3000:]
        lines = out.stderr.strip().splitlines()
        assert len(lines) == len(set(lines)), lines  # each broken cell named once
        if argv[0] != "sweeps":  # the trials' cells (load_trials reads them; `sweeps` only counts)
            assert {ln.split(" (")[0] for ln in lines if "trial" in ln} >= expected, lines
    assert "warning: sweep big-grid: its spec_json column holds malformed JSON" in out.stderr
    back = load_export(tmp_path / "x.csv.gz").set_index("trial_id")
    assert back.loc[3, "returns"] == [] and back.loc[5, "extra"] == {} and back.loc[7, "firing_rates"] == []
    unharmed = [i for i in good.index if i not in (3, 5, 7, 9)]
    assert back.loc[unharmed, "metric"].tolist() == good.loc[unharmed, "metric"].tolist()
    assert back.loc[unharmed, "returns"].tolist() == good.loc[unharmed, "returns"].tolist()
    assert (tmp_path / "dash" / BIG / "index.html").exists()
    assert hashlib.sha256(Path(db).read_bytes()).hexdigest()  # the database is still there to repair


def test_the_optuna_tables_we_share_a_file_with_are_optunas() -> None:
    from optuna.storages._rdb import models

    from snnsweep.results.schema import OPTUNA_TABLES

    assert {m.__tablename__ for m in vars(models).values() if hasattr(m, "__tablename__")} | {"alembic_version"} \
        == OPTUNA_TABLES


IN_MEMORY = ["sqlite://", "sqlite:///:memory:", "sqlite:///file::memory:?uri=true",
             "sqlite:///file:x?mode=memory&uri=true"]


@pytest.mark.parametrize("url", IN_MEMORY)
def test_an_in_memory_database_is_refused_before_anything_trains(url, tmp_path, capsys) -> None:
    for argv in (["grid", "cartpole", "--preset", "smoke", "--executor", "inline", "--storage", str(tmp_path / "st"),
                  "--dashboards", str(tmp_path / "d")], ["sweeps"], ["query", "SELECT 1"]):
        code, err = run_cli_main([*argv, "--db", url], capsys)
        assert code == 2 and "is an in-memory database" in only_line(err), err
    assert list(tmp_path.iterdir()) == []


def test_mode_ro_is_honoured_by_readers_and_refused_by_writers(tmp_path, capsys) -> None:
    db = big_grid_db(str(tmp_path / "r.db"), episodes=110, side=3)
    files = {p: p.read_bytes() for p in tmp_path.iterdir()}
    url = f"sqlite:///{db}?mode=ro"
    for argv in (["sweeps"], ["results", BIG], ["export", BIG, "--out", str(tmp_path / "x.csv.gz")]):
        code, err = run_cli_main([*argv, "--db", url], capsys)
        assert code == 0 and not err.strip(), err
    code, err = run_cli_main(["grid", "cartpole", "--preset", "smoke", "--executor", "inline", "--db", url,
                               "--storage", str(tmp_path / "st"), "--dashboards", str(tmp_path / "d")], capsys)
    assert code == 2 and "asks for a read-only database (mode=ro), and this command stores results" in \
        only_line(err), err
    assert {p: p.read_bytes() for p in files} == files and not (tmp_path / "st").exists()
    assert len(load_export(tmp_path / "x.csv.gz")) == 72
