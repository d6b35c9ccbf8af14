"""Fault injection: crashes, kills, full disks, concurrent readers and bad input never cost results.

Real parts only: the real CLI in subprocesses, real SQLite files, real Ray, real training (the smoke
preset and tiny budgets). What other test files already prove is not repeated here; docs/RELIABILITY.md
maps every case of the issue to its test. The `lifecycle` tests share one sweep and run in file order:
a SIGKILL inside a results write, SIGKILLs at seeded times, a full disk, then a resume to the end while
readers and a second driver hit the database; each test also works alone (the sweep resumes from
whatever state it is in), and each checks that nothing recorded before it was lost or changed.
"""
from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import random
import re
import resource
import shlex
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import pandas as pd
import pytest
import torch

from snnsweep.errors import UserError
from snnsweep.results import connect, load_trials, run_query
from snnsweep.results.store import FAULT_PAUSE_ENV
from snnsweep.spec import find_spec, load_spec, parse_spec
from snnsweep.sweep.driver import run_sweep
from support.cli import cli_argv, folder_options, last_error_line, run_cli, run_cli_main
from support.databases import trial_statuses
from support.grid_specs import grid_spec
from support.processes import alive, children, default_sigint, kill, wait_for
from support.reliability_data import BIG, big_grid_db

pytestmark = pytest.mark.timeout(300)  # a hung subprocess fails its test instead of the whole run

SMOKE = "cartpole-grid-smoke"
LIFE = "life"
LIFE_TRIALS = 6
LIFE_EPISODES = 200


# at LIFE_EPISODES a trial trains for about a second, longer than a seeded kill's delay (up to 0.4 s),
# so the kills leave trials for the full-disk and resume tests (at 10 episodes a trial took 0.1 s and
# one seeded kill saw four results)
LIFE_SPEC = grid_spec(LIFE, [0.5, 0.6, 0.7, 0.8, 0.9, 1.0], episodes=LIFE_EPISODES)
# one member of the smoke preset, alone: the same DQN settings (CartPole-v0, 12 episodes)
ONE_OF_SMOKE = grid_spec("one-of-smoke", [1.0], episodes=12, encoding="two-neuron")
# a learning rate so large that Adam's second step overflows the loss of every member whose hidden
# layers spike (threshold 0.5); a member with an unreachable threshold never spikes and stays finite
DIVERGING = grid_spec("diverging", [1.0], episodes=12, threshold=(0.5, 1e30), agent="lr = 1e17", population_size=2)


# --- shared fixtures ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The smoke grid trained in-process into a fresh database: key -> (returns, firing rates, checkpoint)."""
    root = tmp_path_factory.mktemp("reference")
    engine = connect(str(root / "ref.db"))
    out = run_sweep(engine, load_spec(find_spec("cartpole", "grid"), "smoke"), root / "st", executor="inline")
    assert (out.completed, out.failed) == (4, 0)
    df = load_trials(engine, SMOKE)
    engine.dispose()
    by_key = {r.key: (r.returns, r.firing_rates, Path(r.checkpoint_path).read_bytes()) for r in df.itertuples()}
    return {"db": root / "ref.db", "trials": df, "by_key": by_key}


@pytest.fixture(scope="module")
def life(tmp_path_factory):
    """The lifecycle sweep's folder, and what its completed trials looked like after each test."""
    root = tmp_path_factory.mktemp("life")
    (root / "life.toml").write_text(LIFE_SPEC)
    return {"dir": root, "kept": {}}


# --- the lifecycle sweep: kills, a full disk, readers and a second driver -------------------------
def _completed(db: Path) -> dict[str, tuple]:
    """key -> (finished_at, metric, returns, checkpoint sha256) of every completed trial, read-only."""
    if not db.exists():
        return {}
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=30)
    try:
        rows = con.execute("SELECT key, finished_at, metric, returns, checkpoint_sha256, checkpoint_path "
                           "FROM snn_trials WHERE status = 'completed'").fetchall()
    except sqlite3.OperationalError:
        return {}
    finally:
        con.close()
    for *_, sha, path in rows:  # every recorded checkpoint is the file it names
        assert hashlib.sha256(Path(path).read_bytes()).hexdigest() == sha
    return {k: (f, m, r, s) for k, f, m, r, s, _ in rows}


def _driver_pid(db: Path) -> int | None:
    try:
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=30)
        try:
            row = con.execute("SELECT driver_pid FROM snn_sweeps WHERE name = ?", (LIFE,)).fetchone()
        finally:
            con.close()
    except sqlite3.OperationalError:
        return None
    return row[0] if row else None


def _check_nothing_lost(life: dict) -> dict[str, tuple]:
    """Integrity ok, one row per trial, and every trial completed before is still there, unchanged."""
    db = life["dir"] / "r.db"
    con = sqlite3.connect(db)
    try:
        assert con.execute("PRAGMA integrity_check").fetchone() == ("ok",)
        keys = [k for (k,) in con.execute("SELECT key FROM snn_trials")]
    finally:
        con.close()
    assert len(keys) == len(set(keys)) == LIFE_TRIALS
    now = _completed(db)
    assert {k: now.get(k) for k in life["kept"]} == life["kept"], "a recorded result was lost or changed"
    life["kept"] = now
    return now


def _start(life: dict, *args: str, env: dict | None = None, preexec=None) -> subprocess.Popen:  # noqa: ANN001
    d = life["dir"]
    argv = args or ("grid", str(d / "life.toml"))
    return subprocess.Popen(cli_argv(*argv, "--executor", "inline", folder=d), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=d, env={**os.environ, **(env or {})}, preexec_fn=preexec)


@pytest.mark.slow
def test_driver_sigkilled_inside_a_results_write_loses_only_that_write(life):
    d = life["dir"]
    marker = d / "in-write"
    proc = _start(life, env={FAULT_PAUSE_ENV: str(marker), "SNNSWEEP_FAULT_PAUSE_S": "30"})
    try:
        wait_for(proc, marker.exists, "the first results transaction")
        con = sqlite3.connect(f"file:{d / 'r.db'}?mode=ro", uri=True, timeout=30)
        in_write = [k for (k,) in con.execute("SELECT key FROM snn_trials WHERE status = 'running'")]
        con.close()
        kill(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert len(in_write) == 1
    con = sqlite3.connect(d / "r.db")
    status, tid, ckpt = con.execute("SELECT status, id, checkpoint_path FROM snn_trials WHERE key = ?", in_write).fetchone()
    con.close()
    # its checkpoint file was written (before the transaction) but no committed row names it
    assert status == "running" and ckpt is None
    assert (d / "st" / "checkpoints" / LIFE / f"{tid}.pt").exists()
    _check_nothing_lost(life)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_driver_sigkilled_at_a_seeded_time_loses_and_duplicates_nothing(life, seed):
    rng = random.Random(seed)
    db = life["dir"] / "r.db"
    base = len(_completed(db))
    assert base < LIFE_TRIALS - 2, "the lifecycle sweep ran out of trials"
    # seed 0: 0.30 s after one more result; 1: 0.23 s and 2: 0.04 s after the driver claimed the sweep
    wait_done, delay = base + rng.randint(0, 1), rng.uniform(0.0, 0.4)
    proc = _start(life)
    try:
        wait_for(proc, lambda: _driver_pid(db) == proc.pid, "the driver's claim")
        wait_for(proc, lambda: trial_statuses(db).get("completed", 0) >= wait_done, f"{wait_done} results")
        time.sleep(delay)
        assert proc.poll() is None, "the sweep finished before it was killed"
        kill(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
    print(f"seed {seed}: killed {delay:.2f} s after {wait_done} results; then {trial_statuses(db)}")
    _check_nothing_lost(life)


@pytest.mark.slow
def test_a_full_disk_mid_sweep_is_one_clear_error_and_keeps_the_results(life):
    """RLIMIT_FSIZE, lowered on the running driver to the database's current size, makes the next write
    fail as a full disk does (EFBIG instead of ENOSPC; Python ignores SIGXFSZ)."""
    d = life["dir"]
    db = d / "r.db"
    base = len(_completed(db))
    proc = _start(life)
    try:
        wait_for(proc, lambda: trial_statuses(db).get("completed", 0) > base, "one more result")
        limit = max(p.stat().st_size for p in d.glob("r.db*"))
        resource.prlimit(proc.pid, resource.RLIMIT_FSIZE, (limit, limit))
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 2, stderr
    line = last_error_line(stderr)
    assert line.startswith(f"error: cannot write results to {db}") and "disk full or read-only" in line
    # the whole command that finishes the sweep: every folder and option this one was given
    hint = shlex.join(["snnsweep", "resume", LIFE, "--db", str(db), "--storage", str(d / "st"), "--dashboards",
                       str(d / "dash"), "--executor", "inline"])
    assert line.endswith(f"finish the sweep with `{hint}`"), line
    kept = _check_nothing_lost(life)
    assert len(kept) > base and len(kept) < LIFE_TRIALS


def test_a_checkpoint_that_does_not_fit_on_the_disk_leaves_no_temporary_file(tmp_path):
    """A full checkpoint folder (RLIMIT_FSIZE in a child process) fails the write; the old checkpoint
    stays whole and no temporary file is left beside it."""
    target = tmp_path / "ckpt" / "7.pt"
    target.parent.mkdir()
    target.write_bytes(b"old checkpoint")
    child = f"""
import errno, resource, sys
from pathlib import Path
from snnsweep.files import write_atomic
resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))  # Python ignores SIGXFSZ: the write gets EFBIG
try:
    write_atomic(Path({str(target)!r}), bytes(100_000))
except OSError as exc:
    sys.exit(0 if exc.errno == errno.EFBIG else 3)
sys.exit(4)
"""
    assert subprocess.run([sys.executable, "-c", child], timeout=60).returncode == 0
    assert target.read_bytes() == b"old checkpoint"
    assert [p.name for p in target.parent.iterdir()] == ["7.pt"]


@pytest.mark.slow
def test_readers_and_a_second_driver_while_the_sweep_resumes_to_the_end(life, tmp_path, capsys):
    """query / results / report / Optuna's storage read while every write holds the lock for 5 s; a
    second driver on the same sweep is refused; the resume then finishes with one result per trial.

    The hold is what keeps the first driver alive while the second starts (about a second of imports
    and setup, more on a loaded machine): its few remaining trials train in well under a second, so
    with a short hold it could finish and release the sweep before the second driver looked. The
    second driver only reads, so it runs inside the first held write."""
    import optuna

    from snnsweep.dashboards import render_sweep
    from snnsweep.dashboards.text import show_results

    d = life["dir"]
    db = d / "r.db"
    marker = d / "writes"
    marker.unlink(missing_ok=True)
    proc = _start(life, "resume", LIFE, env={FAULT_PAUSE_ENV: str(marker), "SNNSWEEP_FAULT_PAUSE_S": "5"})
    errors: list[str] = []
    rounds = [0]

    def read_forever() -> None:
        while proc.poll() is None:
            try:
                run_query(str(db), "SELECT status, count(*) AS n FROM snn_trials GROUP BY status")
                show_results(LIFE, str(db), 3, stream=io.StringIO())
                render_sweep(str(db), LIFE, tmp_path / "dash")
                rounds[0] += 1
                time.sleep(0.5)  # leave the driver some CPU on a 2-core machine
            except Exception as exc:  # noqa: BLE001  (any failure of a reader is the finding)
                errors.append(f"{type(exc).__name__}: {exc}")

    try:
        wait_for(proc, marker.exists, "a held write lock")
        reader = threading.Thread(target=read_forever)
        reader.start()
        # the second driver first, while the first one holds its write: it only reads the claim. (Optuna's
        # storage writes its schema, so it waits for the held write to commit.)
        t0 = time.monotonic()  # the second driver: the console entry point in this process (another pid)
        code, second_err = run_cli_main(["resume", LIFE, "--executor", "inline", *folder_options(d)], capsys)
        t1 = time.monotonic()
        optuna.logging.set_verbosity(optuna.logging.WARNING)
        assert optuna.storages.RDBStorage(f"sqlite:///{db}").get_all_studies() == []  # what optuna-dashboard does
        stdout, stderr = proc.communicate(timeout=300)
        reader.join(timeout=120)
        print(f"second driver {t1 - t0:.1f} s, the rest {time.monotonic() - t1:.1f} s, {rounds[0]} reader rounds, "
              f"{len(marker.read_text().splitlines())} held writes")
    finally:
        if proc.poll() is None:
            proc.kill()
    assert code == 2
    assert last_error_line(second_err).startswith(f"error: sweep '{LIFE}' is already being run by process {proc.pid}")
    assert errors == [] and rounds[0] >= 2, (errors, rounds)
    assert len(marker.read_text().splitlines()) >= 1
    assert proc.returncode == 0, stderr
    assert f"{LIFE_TRIALS} completed, 0 failed of {LIFE_TRIALS}" in stdout
    kept = _check_nothing_lost(life)
    assert len(kept) == LIFE_TRIALS
    con = sqlite3.connect(db)
    assert con.execute("SELECT status, driver_pid FROM snn_sweeps WHERE name = ?", (LIFE,)).fetchone() == ("completed", None)
    assert all(json.loads(r) and len(json.loads(r)) == LIFE_EPISODES for (r,) in con.execute("SELECT returns FROM snn_trials"))
    con.close()


# --- a Ray worker killed mid-population ------------------------------------------------------------
class WorkerKiller:
    """A Reporter that, once a population is training, SIGKILLs the Ray worker process running it."""

    def __init__(self) -> None:
        self.killed: list[tuple[int, int]] = []

    def start(self, sweep, total, done, failed):  # noqa: ANN001
        pass

    def update(self, done, failed, running, partial):  # noqa: ANN001
        if self.killed or not running:
            return
        for pid in children(os.getpid()):
            try:
                title = open(f"/proc/{pid}/cmdline", "rb").read()
            except OSError:
                continue
            if title.startswith(b"ray::_ray_population"):  # Ray titles a worker after the task it runs
                os.kill(pid, signal.SIGKILL)
                self.killed.append((pid, done))
                return

    def stop(self):
        pass


@pytest.mark.slow
def test_ray_worker_sigkilled_mid_population_is_retried_with_one_result_per_trial(tmp_path, ray_tmp, reference):
    engine = connect(str(tmp_path / "ray.db"))
    killer = WorkerKiller()
    out = run_sweep(engine, load_spec(find_spec("cartpole", "grid"), "smoke"), tmp_path / "st", executor="ray",
                    workers=2, reporter=killer)
    df = load_trials(engine, SMOKE)
    engine.dispose()
    assert len(killer.killed) == 1 and killer.killed[0][1] < 4, killer.killed
    assert alive({killer.killed[0][0]}) == []
    assert (out.completed, out.failed) == (4, 0)
    assert len(df) == df["key"].nunique() == 4 and set(df["status"]) == {"completed"}
    assert set(df["attempts"]) == {1}  # Ray's retry is inside one submission; the driver submitted each once
    for r in df.itertuples():  # the retried population trained exactly what an undisturbed run trains
        returns, rates, ckpt = reference["by_key"][r.key]
        assert r.returns == returns and r.firing_rates == rates
        assert Path(r.checkpoint_path).read_bytes() == ckpt


@contextlib.contextmanager
def _read_only_copy(src: Path, tmp: Path):  # noqa: ANN202
    """A copy of database `src` in a folder nobody may write: permission bits for a normal user; root
    ignores those, so for root a tmpfs remounted read-only (skipped where mounting is not allowed)."""
    folder = tmp / "ro"
    folder.mkdir()
    mounted = False
    if os.getuid() == 0:
        if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16m", "tmpfs", str(folder)], capture_output=True).returncode:
            pytest.skip("running as root without permission to mount a tmpfs: cannot make a folder read-only")
        mounted = True
    db = folder / "ro.db"
    a, b = sqlite3.connect(src), sqlite3.connect(db)
    a.backup(b)
    a.close()
    b.close()
    try:
        if mounted:
            subprocess.run(["mount", "-o", "remount,ro", str(folder)], check=True)
        else:
            db.chmod(0o444)
            folder.chmod(0o555)
        yield db
    finally:
        if mounted:
            subprocess.run(["umount", str(folder)], check=True)
        else:
            folder.chmod(0o755)


@pytest.mark.slow
def test_a_read_only_database_is_one_clear_error_and_stays_untouched(reference, tmp_path):
    """`resume` on a database in a folder that cannot be written: one line, exit 2, nothing changed."""
    with _read_only_copy(reference["db"], tmp_path) as db:
        before = db.read_bytes()
        proc = run_cli("resume", SMOKE, "--retry-failed", "--db", str(db), "--storage", str(tmp_path / "st"), "--dashboards",
                       str(tmp_path / "dash"), "--executor", "inline", cwd=tmp_path, timeout=120)
        after, names = db.read_bytes(), sorted(p.name for p in db.parent.iterdir())
    assert proc.returncode == 2, proc.stderr
    line = last_error_line(proc.stderr)
    assert str(db) in line and re.search(r"readonly|read-only|unable to open", line), line
    assert after == before and names == ["ro.db"]


# --- Ctrl-C while the dashboards render -------------------------------------------------------------
def _holds_open(pid: int, path: Path) -> bool:
    try:
        return any(os.readlink(f"/proc/{pid}/fd/{fd}") == str(path) for fd in os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return False


@pytest.mark.slow
def test_sigint_while_report_renders_leaves_a_whole_page_and_can_be_rerun(tmp_path):
    from snnsweep.dashboards import render_sweep

    db = Path(big_grid_db(str(tmp_path / "big.db")))
    out = tmp_path / "dash"
    page = render_sweep(str(db), BIG, out)
    old = page.read_bytes()
    db_bytes = db.read_bytes()
    for seed in (0, 1):
        delay = random.Random(seed).uniform(0.0, 1.0)
        proc = subprocess.Popen(cli_argv("report", BIG, "--db", str(db), "--out", str(out)), stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, preexec_fn=default_sigint)
        try:
            wait_for(proc, lambda: _holds_open(proc.pid, db), "the report to open the database")
            time.sleep(delay)
            interrupted = proc.poll() is None
            proc.send_signal(signal.SIGINT)
            _, stderr = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
        print(f"seed {seed}: SIGINT {delay:.2f} s after the database was opened, exit {proc.returncode}")
        if interrupted and proc.returncode != 0:
            assert proc.returncode in (1, 130) and "Traceback" not in stderr, stderr
        now = page.read_bytes()
        assert now == old or now.rstrip().endswith(b"</html>")  # the old page, or a whole new one
        assert not list(out.rglob("*.tmp")), "a temporary file was left behind"
    assert db.read_bytes() == db_bytes  # rendering never writes the database
    assert render_sweep(str(db), BIG, out) == page and page.read_bytes().rstrip().endswith(b"</html>")


# --- a diverging trial -------------------------------------------------------------------------------
@pytest.mark.slow
def test_a_trial_whose_training_turns_nan_fails_with_its_reason_and_the_rest_completes(tmp_path):
    engine = connect(str(tmp_path / "nan.db"))
    out = run_sweep(engine, parse_spec(DIVERGING, "diverging.toml"), tmp_path / "st", executor="inline")
    df = load_trials(engine, "diverging").set_index("threshold")
    sweep_status = run_query(str(tmp_path / "nan.db"), "SELECT status FROM snn_sweeps")["status"].tolist()
    engine.dispose()
    assert (out.completed, out.failed) == (1, 1) and sweep_status == ["completed"]
    failed, ok = df.loc[0.5], df.loc[1e30]
    assert failed.status == "failed" and re.search(r"NaN/inf at update \d+", failed.error), failed.error
    assert ok.status == "completed" and pd.isna(ok.error) and len(ok.returns) == 12 and ok.checkpoint_path


# --- determinism -------------------------------------------------------------------------------------
@pytest.mark.slow
def test_a_trial_alone_equals_the_same_trial_inside_the_smoke_sweep(tmp_path, reference):
    engine = connect(str(tmp_path / "one.db"))
    run_sweep(engine, parse_spec(ONE_OF_SMOKE, "one.toml"), tmp_path / "st", executor="inline")
    (alone,) = load_trials(engine, "one-of-smoke").itertuples()
    engine.dispose()
    returns, rates, ckpt = reference["by_key"][alone.key]  # smoke trained it in a population of two
    assert alone.returns == returns and alone.firing_rates == rates
    assert Path(alone.checkpoint_path).read_bytes() == ckpt


# --- bad input: one line, exit 2, nothing written ----------------------------------------------------
@pytest.mark.parametrize("name", ["../escape", "a/b", "x'; DROP TABLE snn_trials; --", "..", "a\\b"])
def test_bad_sweep_names_on_the_command_line_write_nothing(name, tmp_path, capsys):
    code, err = run_cli_main(["grid", "cartpole", "--preset", "smoke", "--name", name, *folder_options(tmp_path)], capsys)
    assert code == 2 and last_error_line(err).startswith(f"error: invalid sweep name {name!r}")
    assert list(tmp_path.iterdir()) == [] and not (tmp_path.parent / "escape").exists()


@pytest.mark.parametrize("command", [["results", "s"], ["sweeps"], ["report", "s"], ["resume", "s"],
                                     ["grid", "cartpole", "--preset", "smoke"]])
def test_a_file_that_is_not_a_database_or_is_newer_is_refused_untouched(command, tmp_path, capsys):
    from snnsweep.results import SCHEMA_VERSION

    junk = tmp_path / "junk.db"
    junk.write_bytes(b"not sqlite at all " * 64)
    newer = tmp_path / "newer.db"
    con = sqlite3.connect(newer)
    con.executescript(f"CREATE TABLE snn_meta (key TEXT PRIMARY KEY, value TEXT);"
                      f"INSERT INTO snn_meta VALUES ('schema_version', '{SCHEMA_VERSION + 1}');")
    con.close()
    for db, message in ((junk, "is not a valid SQLite database"), (newer, "newer than this snnsweep")):
        before = db.read_bytes()
        extra = ["--out" if command[0] == "report" else "--dashboards", str(tmp_path / "dash")] if command[0] in (
            "report", "grid", "resume") else []
        code, err = run_cli_main([*command, "--db", str(db), *extra], capsys)
        assert code == 2 and message in last_error_line(err), err
        assert db.read_bytes() == before
        assert sorted(p.name for p in tmp_path.iterdir()) == ["junk.db", "newer.db"]


@pytest.mark.slow
def test_emulate_a_trial_whose_checkpoint_is_missing(reference, capsys):
    trial = reference["trials"].iloc[0]
    path = Path(trial.checkpoint_path)
    hidden = path.with_name(path.name + ".hidden")
    path.rename(hidden)
    try:
        code, err = run_cli_main(["emulate", str(trial.trial_id), "--db", str(reference["db"]), "--episodes", "1"], capsys)
    finally:
        hidden.rename(path)
    assert code == 2 and last_error_line(err) == f"error: checkpoint not found: {path}"


def test_a_ray_client_address_is_one_clear_line(monkeypatch):
    from snnsweep.sweep.executors import make_executor

    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    with pytest.raises(UserError, match=r"cannot join the Ray cluster at 'ray://127\.0\.0\.1:1': Ray Client requires") as err:
        make_executor("ray", "ray://127.0.0.1:1", 1)
    assert "\n" not in str(err.value)


# --- security --------------------------------------------------------------------------------------
class _Payload:
    """Unpickling this runs open(marker, 'w'): what a malicious checkpoint would do with os.system."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def test_a_checkpoint_carrying_a_pickle_payload_is_refused_not_run(tmp_path, capsys):
    from snnsweep.agents.common import load_state_dict_bytes
    from snnsweep.emulator import load_checkpoint

    marker = tmp_path / "payload-ran"
    evil = tmp_path / "evil.pt"
    torch.save({"weights.0": torch.zeros(1, 4, 8), "x": _Payload(marker)}, evil)
    with pytest.raises(UserError, match="not a checkpoint torch can load safely"):
        load_checkpoint(evil)
    with pytest.raises(Exception, match="Weights only load failed"):
        load_state_dict_bytes(evil.read_bytes())  # what the dashboards and workers use
    code, err = run_cli_main(["emulate-checkpoint", str(evil), "--config", '{"env_id": "CartPole-v1", "sim_time": 3}'],
                              capsys)
    assert code == 2 and "not a checkpoint torch can load safely" in last_error_line(err)
    assert not marker.exists()
    torch.load(evil, weights_only=False)  # the payload is real: an unsafe load runs it
    assert marker.exists()


@pytest.mark.slow
def test_serve_binds_loopback_by_default(reference, tmp_path):
    from snnsweep.dashboards import render_sweep

    render_sweep(str(reference["db"]), SMOKE, tmp_path / "dash")
    proc = subprocess.Popen(cli_argv("serve", "--out", str(tmp_path / "dash"), "--port", "0"), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"},
                            preexec_fn=default_sigint)
    try:
        line = proc.stdout.readline()
        port = int(re.search(r"at http://127\.0\.0\.1:(\d+)/", line).group(1))
        listening = [ln.split()[3] for ln in subprocess.run(["ss", "-tlnpH"], capture_output=True, text=True).stdout
                     .splitlines() if f"pid={proc.pid}," in ln]
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert listening == [f"127.0.0.1:{port}"]
    assert proc.returncode == 0
