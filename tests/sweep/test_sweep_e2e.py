"""End to end on real parts: the smoke grid on an embedded local Ray into a real SQLite file, determinism,
and resume after the driver is interrupted (SIGINT) or killed (SIGKILL)."""
from __future__ import annotations

import hashlib
import os
import re
import signal
import sqlite3
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from snnsweep.agents.common import load_state_dict_bytes
from snnsweep.agents.hardware import cpu_isa, cpu_model
from snnsweep.results import connect, load_sweeps, load_trials
from snnsweep.spec import find_spec, load_spec
from snnsweep.sweep.driver import run_sweep
from support.cli import cli_argv, run_cli
from support.databases import trial_statuses
from support.grid_specs import RESUME_EPISODES, RESUME_SPEC
from support.processes import alive, children, default_sigint, kill_leftovers

pytestmark = pytest.mark.slow

LOOPBACK = {"127.0.0.1", "::ffff:127.0.0.1", "::1"}
# the smoke preset of sweeps/cartpole-grid.toml, written out here so that the test can fail
SMOKE_ROWS = {(a, a, 0.5, 3, enc, "reference", 0, 0.0) for a in (0.5, 1.0) for enc in ("one-neuron", "two-neuron")}


def _non_loopback(pids: set[int]) -> list[str]:
    """TCP sockets of `pids` (listening or connected) whose address is not loopback."""
    lines = subprocess.run(["ss", "-tanpH"], capture_output=True, text=True).stdout.splitlines()
    bad = []
    for line in lines:
        owners = {int(p) for p in re.findall(r"pid=(\d+)", line)}
        if not owners & pids:
            continue
        state, local, peer = line.split()[0], line.split()[3], line.split()[4]
        local_host, peer_host = (a.rsplit(":", 1)[0].strip("[]") for a in (local, peer))
        if local_host not in LOOPBACK or (state != "LISTEN" and peer_host not in LOOPBACK):
            bad.append(line)
    return bad


class LoopbackProbe:
    """A Reporter that, while populations train, checks every socket of the driver and its Ray processes."""

    def __init__(self) -> None:
        self.checked, self.bad, self.updates = 0, [], 0
        self.worker_nice: dict[int, int] = {}  # Ray worker pid -> its niceness (Ray's own default is 15)

    def start(self, sweep, total, done, failed):
        pass

    def update(self, done, failed, running, partial):
        self.updates += 1
        if running and self.checked < 3:
            pids = children(os.getpid()) | {os.getpid()}
            self.bad += _non_loopback(pids)
            for pid in pids:
                try:
                    if open(f"/proc/{pid}/cmdline", "rb").read().startswith(b"ray::"):
                        self.worker_nice[pid] = os.getpriority(os.PRIO_PROCESS, pid)
                except OSError:
                    pass
            self.checked += 1

    def stop(self):
        pass


def _rows(df):
    return {(r.alpha, r.beta, r.threshold, int(r.sim_time), r.encoding, r.timing, int(r.seed), r.sigma)
            for r in df.itertuples()}


def test_smoke_grid_on_local_ray_then_inline_is_identical(tmp_path, ray_tmp):
    spec = load_spec(find_spec("cartpole", "grid"), "smoke")
    engine = connect(str(tmp_path / "ray.db"))
    probe = LoopbackProbe()
    out = run_sweep(engine, spec, tmp_path / "storage", executor="ray", workers=2, reporter=probe)
    assert (out.sweep, out.total, out.completed, out.failed) == ("cartpole-grid-smoke", 4, 4, 0)
    assert probe.checked >= 1 and probe.bad == [], probe.bad
    # the sweep's workers run at the driver's priority, not at Ray's default nice 15
    assert probe.worker_nice and set(probe.worker_nice.values()) == {os.getpriority(os.PRIO_PROCESS, 0)}, probe.worker_nice
    df = load_trials(engine, "cartpole-grid-smoke")
    assert _rows(df) == SMOKE_ROWS and len(df) == 4
    episodes = spec.agent["episodes"]
    for r in df.itertuples():
        assert r.status == "completed" and r.error is None and r.algorithm == "dqn" and r.env_id == "CartPole-v0"
        assert len(r.returns) == episodes and all(8 <= x <= 200 for x in r.returns)
        expect = np.convolve(r.returns, np.ones(100) / 100, "valid").max() if episodes >= 100 else None
        assert (r.metric is None or np.isnan(r.metric)) if expect is None else r.metric == pytest.approx(expect)
        assert bool(r.solved) == (expect is not None and expect >= 195)
        assert 0 < r.firing_rate_l1 < 1 and 0 < r.firing_rate_l2 < 1
        data = Path(r.checkpoint_path).read_bytes()
        assert hashlib.sha256(data).hexdigest() == r.checkpoint_sha256
        assert Path(r.checkpoint_path) == tmp_path.resolve() / "storage" / "checkpoints" / "cartpole-grid-smoke" / f"{r.trial_id}.pt"
        state = load_state_dict_bytes(data)
        assert all(v.shape[0] == 1 for v in state.values())  # one member's slice
        assert r.host and r.env_steps >= sum(r.returns)
        assert r.extra["cpu"] == cpu_model() and all(f in r.extra["cpu"] for f in cpu_isa())  # what its floats ran on
    sweeps = load_sweeps(engine)
    assert sweeps[["sweep", "status", "completed", "pending"]].values.tolist() == [["cartpole-grid-smoke", "completed", 4, 0]]
    # the same sweep again in a fresh database, in-process and with other population splits: identical results
    engine2 = connect(str(tmp_path / "inline.db"))
    run_sweep(engine2, spec, tmp_path / "storage2", executor="inline")
    df2 = load_trials(engine2, "cartpole-grid-smoke")
    for a, b in zip(df.itertuples(), df2.itertuples()):
        assert a.key == b.key and a.returns == b.returns and a.firing_rate_l1 == b.firing_rate_l1
        assert Path(a.checkpoint_path).read_bytes() == Path(b.checkpoint_path).read_bytes()
    # running the finished sweep again trains nothing
    again = run_sweep(engine2, spec, tmp_path / "storage2", executor="inline")
    assert (again.trained_now, again.completed) == (0, 4)
    engine.dispose()
    engine2.dispose()


def _interrupt_then_resume(tmp_path: Path, sig: int, resume_executor: str) -> None:
    spec = tmp_path / "resume-test.toml"
    spec.write_text(RESUME_SPEC)
    db = tmp_path / "r.db"
    # the driver starts with SIGINT's default action (default_sigint says why)
    proc = subprocess.Popen(cli_argv("grid", str(spec), "--workers", "2", folder=tmp_path), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=tmp_path, preexec_fn=default_sigint)
    try:
        deadline = time.monotonic() + 150
        while trial_statuses(db).get("completed", 0) < 1:
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "no trial finished in time"
            time.sleep(0.2)
        descendants = children(proc.pid)
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    before = trial_statuses(db)
    assert before.get("completed", 0) < 4, "the sweep finished before it was interrupted"
    if sig in (signal.SIGINT, signal.SIGTERM):  # `kill` stops a sweep as cleanly as Ctrl-C
        assert proc.returncode == 130, stderr
        assert "resume with: snnsweep resume resume-test" in stderr
        assert "running" not in before  # trials in flight went back to pending
    else:
        assert proc.returncode == -signal.SIGKILL
    t_kill = time.monotonic()
    while alive(descendants) and time.monotonic() - t_kill < 30:  # Ray's processes notice their driver is gone
        time.sleep(0.5)
    print(f"Ray processes gone {time.monotonic() - t_kill:.1f} s after the driver ended")
    survivors = [(pid, open(f"/proc/{pid}/cmdline").read().replace("\0", " ")[:100]) for pid in alive(descendants)]
    kill_leftovers(descendants)
    assert survivors == [], f"Ray processes outlived the driver: {survivors}"
    con = sqlite3.connect(db)
    assert con.execute("PRAGMA integrity_check").fetchone() == ("ok",)
    done_before = dict(con.execute("SELECT key, finished_at FROM snn_trials WHERE status = 'completed'").fetchall())
    con.close()
    res = run_cli("resume", "resume-test", "--workers", "2", "--executor", resume_executor, folder=tmp_path, timeout=300,
                  cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert "4 completed, 0 failed of 4" in res.stdout
    con = sqlite3.connect(db)
    rows = con.execute("SELECT key, status, finished_at, metric, json_array_length(returns) FROM snn_trials").fetchall()
    assert len(rows) == 4 and {r[1] for r in rows} == {"completed"} and len({r[0] for r in rows}) == 4
    assert all(r[4] == RESUME_EPISODES for r in rows)
    # what was recorded before the interruption was kept, not trained again
    assert {k: f for k, _, f, _, _ in rows if k in done_before} == done_before
    assert con.execute("SELECT status, driver_pid FROM snn_sweeps").fetchone() == ("completed", None)
    con.close()


def test_resume_after_sigint(tmp_path, ray_tmp):
    _interrupt_then_resume(tmp_path, signal.SIGINT, "ray")


def test_resume_after_sigterm(tmp_path, ray_tmp):
    """Ray's core worker installs its own SIGTERM handler in the driver (it aborted with exit 134, no resume hint)."""
    _interrupt_then_resume(tmp_path, signal.SIGTERM, "ray")


def test_resume_after_sigkill(tmp_path, ray_tmp):
    _interrupt_then_resume(tmp_path, signal.SIGKILL, "inline")  # resume in-process: the recovery is the DB's
