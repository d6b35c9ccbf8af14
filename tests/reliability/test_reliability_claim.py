"""One driver per sweep: drivers that race for the same sweep on a fresh database.

The race is run where it is decided, many times: 8 processes x 20 rounds, each round a fresh database
(SQLite file, or a new database on a throwaway PostgreSQL server on loopback), released together by a
file barrier, each opening the database (creating the schema), recording the sweep and claiming it at
the same moment. Exactly one claims each round; the others are refused with one line naming the
winner. Then once through the real CLI: drivers started together train the sweep once.
"""
from __future__ import annotations

import json
import os
import re
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from support import postgres
from support.cli import cli_argv

pytestmark = pytest.mark.timeout(300)

DRIVERS = 8
ROUNDS = 20
# one racing driver: for each round, wait at the barrier, then connect, record the sweep and claim it
RACER = r"""
import json, os, sys, time
from snnsweep.errors import UserError
from snnsweep.results import connect
from snnsweep.results.store import claim_sweep, create_or_verify_sweep

cfg, me = json.load(open(sys.argv[1])), int(sys.argv[2])
folder, results = cfg["dir"], []
trial = dict(index=0, key="k0", population="p", algorithm="dqn", env_id="CartPole-v0", variant="snn", network="snn",
             seed=0, budget=1, budget_unit="episodes", settings={})

def barrier(name):
    open(os.path.join(folder, f"{name}-{me}"), "w").close()
    while not os.path.exists(os.path.join(folder, name)):
        time.sleep(0.0005)

for r, url in enumerate(cfg["urls"]):
    barrier(f"go{r}")
    engine = None
    try:
        engine = connect(url)
        sid = create_or_verify_sweep(engine, name="race", kind="grid", algorithm="dqn", preset="", spec_path="",
                                     spec_toml="", spec_json={}, spec_hash="0" * 64, trials=[trial])
        claim_sweep(engine, sid)
        results.append("claimed")
    except UserError as exc:
        results.append(f"refused: {exc}")
    except Exception as exc:
        results.append(f"crashed: {type(exc).__name__}: {exc}")
    finally:
        if engine is not None:
            engine.dispose()
barrier("exit")  # a winner stays alive (its claim valid) until every racer is done
print(json.dumps({"pid": os.getpid(), "results": results}))
"""


def _race(urls: list[str], folder: Path) -> list[dict]:
    """Run DRIVERS racers over `urls` (one round each); their reports."""
    cfg = folder / "race.json"
    cfg.write_text(json.dumps({"dir": str(folder), "urls": urls}))
    procs = [subprocess.Popen([sys.executable, "-c", RACER, str(cfg), str(i)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for i in range(DRIVERS)]
    try:
        for name in [f"go{r}" for r in range(len(urls))] + ["exit"]:
            deadline = time.monotonic() + 120
            while len(list(folder.glob(f"{name}-*"))) < DRIVERS:
                assert all(p.poll() is None for p in procs), [p.communicate() for p in procs if p.poll() is not None]
                assert time.monotonic() < deadline, f"racers did not reach barrier {name}"
                time.sleep(0.01)
            (folder / name).touch()
        reports = []
        for p in procs:
            out, err = p.communicate(timeout=120)
            assert p.returncode == 0, err[-3000:]
            reports.append(json.loads(out))
        return reports
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()


def _check_one_winner_per_round(reports: list[dict], rounds: int) -> list[int]:
    """Exactly one racer claimed each round, every other one was refused naming it; the winners' pids."""
    winners = []
    for r in range(rounds):
        outcomes = {rep["pid"]: rep["results"][r] for rep in reports}
        claimed = [pid for pid, o in outcomes.items() if o == "claimed"]
        assert len(claimed) == 1, (r, outcomes)
        for pid, o in outcomes.items():
            if pid != claimed[0]:
                assert re.fullmatch(rf"refused: sweep 'race' is already being run by process {claimed[0]} on \S+; "
                                    r"wait for it to finish \(or stop it\) before starting another driver", o), (r, o)
        winners.append(claimed[0])
    return winners


@pytest.mark.slow
def test_racing_drivers_on_sqlite_one_claims_the_rest_are_refused(tmp_path):
    t = time.monotonic()
    dbs = [tmp_path / f"r{r}.db" for r in range(ROUNDS)]
    winners = _check_one_winner_per_round(_race([str(db) for db in dbs], tmp_path), ROUNDS)
    for db, pid in zip(dbs, winners, strict=True):  # the database names the winner as the sweep's driver
        con = sqlite3.connect(db)
        assert con.execute("SELECT driver_pid, status FROM snn_sweeps").fetchall() == [(pid, "running")]
        assert con.execute("SELECT count(*) FROM snn_trials").fetchone() == (1,)
        con.close()
    print(f"{DRIVERS} drivers x {ROUNDS} rounds on SQLite: {time.monotonic() - t:.1f} s")


@pytest.mark.slow
@pytest.mark.skipif(not postgres.AVAILABLE, reason="PostgreSQL's server programs are not installed")
def test_racing_drivers_on_postgresql_one_claims_the_rest_are_refused(postgres_server, tmp_path):
    from sqlalchemy import create_engine, text

    t = time.monotonic()
    urls = [postgres_server.fresh_url() for _ in range(ROUNDS)]
    winners = _check_one_winner_per_round(_race(urls, tmp_path), ROUNDS)
    for url, pid in zip(urls, winners, strict=True):
        engine = create_engine(url)
        with engine.connect() as conn:
            assert conn.execute(text("SELECT driver_pid, status FROM snn_sweeps")).all() == [(pid, "running")]
        engine.dispose()
    print(f"{DRIVERS} drivers x {ROUNDS} rounds on PostgreSQL: {time.monotonic() - t:.1f} s")


@pytest.mark.slow
def test_drivers_started_together_through_the_cli_train_the_sweep_once(tmp_path):
    """The issue's case: `grid cartpole --preset smoke` started together on a fresh database trained every
    trial twice (attempts = 2) in 2 of 8 tries. Now one driver trains; the others are refused in one line
    (or, started after it finished, find nothing to train)."""
    n = 4
    cmd = cli_argv("grid", "cartpole", "--preset", "smoke", "--executor", "inline", folder=tmp_path)
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
             for _ in range(n)]
    runs = [(p.pid, *p.communicate(timeout=240), p.returncode) for p in procs]
    trained = [r for r in runs if r[3] == 0 and "(4 trained now)" in r[1]]
    assert len(trained) == 1, runs
    winner = trained[0][0]
    for pid, out, err, code in runs:
        if pid == winner:
            continue
        if code == 0:  # started after the winner released the sweep: nothing left to train
            assert "(0 trained now)" in out, out
        else:
            assert code == 2 and err.strip().splitlines() == [
                f"error: sweep 'cartpole-grid-smoke' is already being run by process {winner} on {os.uname().nodename}; "
                "wait for it to finish (or stop it) before starting another driver"], err
    con = sqlite3.connect(tmp_path / "r.db")
    assert con.execute("SELECT status, attempts, count(*) FROM snn_trials GROUP BY status, attempts").fetchall() == [
        ("completed", 1, 4)]
    con.close()


def test_the_claims_heartbeat_beats_while_held_and_stops_with_the_claim(tmp_path):
    """A driver busy for minutes (one long Optuna trial) keeps its claim alive for other hosts: the heartbeat is
    written from a thread, not from the driver's loop; it stops when the claim is released, also after an error."""
    import threading

    from snnsweep.results import connect
    from snnsweep.results.schema import Sweep
    from snnsweep.results.store import claim_sweep, create_or_verify_sweep
    from snnsweep.sweep import core

    engine = connect(f"sqlite:///{tmp_path / 'r.db'}")
    trial = dict(index=0, key="k0", population="p", algorithm="dqn", env_id="CartPole-v0", variant="snn",
                 network="snn", seed=0, budget=1, budget_unit="episodes", settings={})
    sid = create_or_verify_sweep(engine, name="beat", kind="grid", algorithm="dqn", preset="", spec_path="",
                                 spec_toml="", spec_json={}, spec_hash="0" * 64, trials=[trial])
    claim_sweep(engine, sid)

    def beat_at():
        with engine.connect() as c:
            return c.execute(Sweep.__table__.select().where(Sweep.id == sid)).mappings().one()["heartbeat_at"]

    first = beat_at()
    beat = core.Heartbeat(engine, sid, every_s=0.05)
    deadline = time.monotonic() + 20
    while beat.beats < 3:
        assert time.monotonic() < deadline, "no heartbeat within 20 s"
        time.sleep(0.02)
    assert beat_at() > first
    beat.stop()
    stopped, at = beat.beats, beat_at()
    time.sleep(0.3)
    assert (beat.beats, beat_at()) == (stopped, at)  # nothing after stop()

    def beating() -> list[str]:
        return [t.name for t in threading.enumerate() if t.name.startswith("snnsweep-heartbeat-")]

    with core.claimed(engine, sid, resumable=()):
        assert beating() == [f"snnsweep-heartbeat-{sid}"]
    assert beating() == []
    with pytest.raises(RuntimeError), core.claimed(engine, sid, resumable=()):
        raise RuntimeError("the body failed")
    assert beating() == []
    with engine.connect() as c:
        assert c.execute(Sweep.__table__.select().where(Sweep.id == sid)).mappings().one()["status"] == "failed"
    engine.dispose()
