"""The results database on real SQLite: schema and pragmas, coexistence with Optuna, writes, loaders, read-only SQL."""
from __future__ import annotations

import hashlib
import os
import sqlite3
import subprocess
import sys

import pandas as pd
import pytest
from sqlalchemy import inspect, text

from snnsweep.errors import UserError
from snnsweep.results import (
    SCHEMA_VERSION,
    TRIAL_COLUMNS,
    connect,
    crossing_counts,
    load_sweeps,
    load_trials,
    run_query,
    store,
)
from snnsweep.results.schema import Base
from support.cli import run_cli

DASHBOARD_COLUMNS = ["alpha", "beta", "threshold", "sim_time", "encoding", "sigma", "timing", "seed", "algorithm",
                     "env_id", "variant", "network", "status", "metric", "solved", "episodes_to_solve",
                     "firing_rate_l1", "firing_rate_l2", "returns", "extra", "trial_id", "sweep"]


def _trial(i: int, alpha: float, sim_time: int, encoding: str) -> dict:
    return dict(index=i, key=f"k{i}", population=f"snn-T{sim_time}", algorithm="dqn", env_id="CartPole-v0",
                variant="snn", network="snn", alpha=alpha, beta=alpha, threshold=0.5, sigma=0.0, sim_time=sim_time,
                encoding=encoding, timing="reference", seed=0, budget=10, budget_unit="episodes", settings={})


def _sweep(engine, name="s", spec_hash="h1", n=4):
    trials = [_trial(i, 0.1 * i, 3 + i % 2, "one-neuron") for i in range(n)]
    return store.create_or_verify_sweep(engine, name=name, kind="grid", algorithm="dqn", preset="smoke", spec_path="x.toml",
                                        spec_toml="# spec", spec_json={"a": 1}, spec_hash=spec_hash, trials=trials)


def _record(tid: int, metric: float, solved: bool, checkpoint: bytes | None = None, emulator=None):
    return store.TrialRecord(tid, "completed", None, "host", 1.5, 100, [10.0, 20.0, metric], metric, solved,
                             3 if solved else None, [0.25, 0.125], {"note": tid}, checkpoint=checkpoint,
                             emulator=emulator, emulator_episodes=2 if emulator else None)


@pytest.fixture
def engine(tmp_path):
    eng = connect(str(tmp_path / "r.db"))
    yield eng
    eng.dispose()


def test_tables_are_prefixed_and_pragmas_set(engine, tmp_path):
    assert all(t.name.startswith("snn_") for t in Base.metadata.sorted_tables)
    assert set(inspect(engine).get_table_names()) == {t.name for t in Base.metadata.sorted_tables}
    with engine.connect() as c:
        assert c.execute(text("PRAGMA journal_mode")).scalar() == "wal"
        assert c.execute(text("PRAGMA foreign_keys")).scalar() == 1
        assert c.execute(text("PRAGMA busy_timeout")).scalar() >= 10_000
        assert c.execute(text("SELECT value FROM snn_meta WHERE key='schema_version'")).scalar() == str(SCHEMA_VERSION)


def test_shares_the_file_with_optuna_without_touching_its_tables(tmp_path):
    import optuna

    url = f"sqlite:///{tmp_path / 'shared.db'}"
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(study_name="o", storage=url)
    study.optimize(lambda t: t.suggest_float("x", 0, 1), n_trials=2)
    before = set(inspect(study._storage.engine).get_table_names()) if hasattr(study._storage, "engine") else None
    eng = connect(url)
    _sweep(eng)
    eng.dispose()
    names = set(sqlite3.connect(tmp_path / "shared.db").execute("SELECT name FROM sqlite_master WHERE type='table'").fetchall())
    names = {n for (n,) in names}
    assert {"studies", "trials", "version_info"} <= names
    if before is not None:
        assert before <= names
    assert len(optuna.load_study(study_name="o", storage=url).trials) == 2
    assert {n for n in names if not n.startswith("snn_")} == {n for n in names if n in (before or names) and not n.startswith("snn_")}


def test_newer_schema_and_non_database_are_refused(tmp_path, engine):
    with engine.begin() as c:
        c.execute(text("UPDATE snn_meta SET value = :v WHERE key = 'schema_version'"), {"v": str(SCHEMA_VERSION + 1)})
    with pytest.raises(UserError, match=f"schema version {SCHEMA_VERSION + 1}, newer than"):
        connect(str(tmp_path / "r.db"))
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(UserError, match="is not a valid SQLite database"):
        connect(str(junk))
    assert junk.read_bytes() == b"this is not sqlite" * 100


def test_same_name_different_spec_is_refused(engine):
    sid = _sweep(engine)
    assert _sweep(engine) == sid  # same name + hash: the same sweep (resume)
    with pytest.raises(UserError, match="different spec.*choose a new --name"):
        _sweep(engine, spec_hash="h2")
    assert load_sweeps(engine)["trials"].tolist() == [4]


def test_record_results_writes_checkpoint_and_loader_columns(engine, tmp_path):
    sid = _sweep(engine)
    ids = list(store.todo_trials(engine, sid).values())
    store.claim_sweep(engine, sid)
    store.mark_running(engine, sid, ids[:2])
    ckpt = b"weights" * 10
    store.record_results(engine, sid, [_record(ids[0], 195.0, True, ckpt, {"retention": 0.9, "float_return": 200.0}),
                                       _record(ids[1], 50.0, False)], tmp_path / "ck")
    df = load_trials(engine, "s")
    assert list(df.columns) == TRIAL_COLUMNS and set(DASHBOARD_COLUMNS) <= set(df.columns)
    assert df["status"].tolist() == ["completed", "completed", "pending", "pending"]
    row = df.iloc[0]
    assert row.returns == [10.0, 20.0, 195.0] and row.metric == 195.0 and bool(row.solved) and row.episodes_to_solve == 3
    assert (row.firing_rate_l1, row.firing_rate_l2) == (0.25, 0.125) and row.extra == {"note": ids[0]}
    assert row.emulator_retention == 0.9 and row.emulator["float_return"] == 200.0
    assert open(row.checkpoint_path, "rb").read() == ckpt
    assert row.checkpoint_sha256 == hashlib.sha256(ckpt).hexdigest()
    assert pd.isna(df.iloc[1].checkpoint_path) and df.iloc[1].emulator is None
    table = crossing_counts(df[df.status == "completed"])
    assert table[["sim_time", "trials", "solved"]].values.tolist() == [[3, 1, 1], [4, 1, 0]]
    # recording a completed trial again (a retried population finishing twice) keeps the first result
    store.record_results(engine, sid, [_record(ids[0], 1.0, False)], tmp_path / "ck")
    assert load_trials(engine, "s").iloc[0].metric == 195.0
    store.release_sweep(engine, sid, "interrupted")
    assert store.todo_trials(engine, sid) == {"k2": ids[2], "k3": ids[3]}


def test_a_live_driver_blocks_a_second_one_and_a_dead_one_does_not(engine):
    sid = _sweep(engine)
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        with engine.begin() as c:
            c.execute(text("UPDATE snn_sweeps SET driver_host=:h, driver_pid=:p, status='running'"),
                      {"h": os.uname().nodename, "p": sleeper.pid})
            c.execute(text("UPDATE snn_trials SET status='running' WHERE key='k0'"))
        with pytest.raises(UserError, match=f"already being run by process {sleeper.pid}"):
            store.claim_sweep(engine, sid)
    finally:
        sleeper.kill()
        sleeper.wait()
    store.claim_sweep(engine, sid)  # its driver is gone: the sweep is ours, its running trial pending again
    assert len(store.todo_trials(engine, sid)) == 4
    assert load_trials(engine, "s")["status"].tolist() == ["pending"] * 4


@pytest.mark.parametrize("sql", [
    "INSERT INTO snn_meta VALUES ('x', 'y')",
    "DELETE FROM snn_trials",
    "DROP TABLE snn_trials",
    "UPDATE snn_sweeps SET name = 'z'",
    "CREATE TABLE evil (x)",
    "PRAGMA query_only = OFF",
    "ATTACH DATABASE '/tmp/snnsweep-evil.db' AS evil",
])
def test_query_refuses_to_write(engine, tmp_path, sql):
    _sweep(engine)
    db = str(tmp_path / "r.db")
    before = (tmp_path / "r.db").read_bytes()
    with pytest.raises(UserError, match="query refused: the results database is opened read-only"):
        run_query(db, sql)
    assert run_query(db, "SELECT count(*) AS n FROM snn_trials")["n"].tolist() == [4]
    assert (tmp_path / "r.db").read_bytes() == before
    assert not os.path.exists("/tmp/snnsweep-evil.db")


def test_query_reads_and_cli_formats(engine, tmp_path):
    _sweep(engine)
    db = str(tmp_path / "r.db")
    df = run_query(db, "SELECT key, alpha FROM snn_trials ORDER BY key")
    assert df["key"].tolist() == ["k0", "k1", "k2", "k3"]
    proc = run_cli("query", "SELECT key FROM snn_trials ORDER BY key LIMIT 2", "--db", db, "--format", "csv",
                   timeout=60)
    assert proc.returncode == 0 and proc.stdout == "key\nk0\nk1\n"
    proc = run_cli("query", "DELETE FROM snn_trials", "--db", db, timeout=60)
    assert proc.returncode == 2 and proc.stderr.startswith("error: query refused")
