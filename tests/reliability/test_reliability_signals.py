"""Ctrl-C at the two moments that need care of their own.

- After a command has done its work, while Python exits: the interpreter puts SIGINT back to its
  default action before it finishes, so an unguarded Ctrl-C there kills the process (exit -2,
  nothing on stderr), e.g. a SIGINT 0.84 s after `report` opened the database, when it has
  finished rendering and is exiting.
- A double Ctrl-C while the embedded Ray starts: unguarded, Ray agents outlive the driver for 60-90 s.

Real CLI in subprocesses, real Ray (loopback), real SQLite.
"""
from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from support.cli import cli_argv
from support.processes import alive, children, default_sigint
from support.reliability_data import BIG, big_grid_db

pytestmark = pytest.mark.timeout(300)


def _started_with(env_entry: str) -> set[int]:
    """Processes whose environment (as they were started) holds `env_entry`, e.g. the test's Ray temp dir."""
    found = set()
    for e in os.listdir("/proc"):
        if e.isdigit() and int(e) != os.getpid():
            try:
                with open(f"/proc/{e}/environ", "rb") as f:
                    if env_entry.encode() in f.read().split(b"\0"):
                        found.add(int(e))
            except OSError:
                pass
    return set(alive(found))


@pytest.mark.slow
def test_sigint_as_report_exits_is_exit_0_or_130_never_a_kill(tmp_path):
    """SIGINT the moment `report` has printed its page (the command is done, Python is exiting)."""
    db = big_grid_db(str(tmp_path / "big.db"), episodes=20)
    codes = []
    for _ in range(4):
        proc = subprocess.Popen(cli_argv("report", BIG, "--db", db, "--out", str(tmp_path / "dash")),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"},
                                preexec_fn=default_sigint)
        try:
            line = proc.stdout.readline()
            proc.send_signal(signal.SIGINT)
            out, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert line.startswith("dashboard: "), (line, err)
        assert proc.returncode in (0, 130) and "Traceback" not in err, (proc.returncode, err)
        codes.append(proc.returncode)
    print("exit codes:", codes)


FAKE_DRIVER = r"""
import os, subprocess, sys, time
from snnsweep.sweep import reaper
marker, pid_file = sys.argv[1], sys.argv[2]
os.environ["SNNSWEEP_RAY_SESSION"] = marker  # what RayExecutor marks its Ray processes with
# an 'agent' that left the driver's tree: its parent (a raylet) exited and it was re-parented to init
parent = subprocess.run([sys.executable, "-c", "import subprocess, sys; "
                         "print(subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(120)'], "
                         "stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL).pid)"],
                        capture_output=True, text=True)
open(pid_file, "w").write(parent.stdout)
watchdog = reaper.start(session_dir=marker)
time.sleep(1.0)  # the watchdog looks at the driver's tree at least once
os._exit(0)  # the driver dies without stopping it
"""


def test_the_watchdog_takes_a_marked_ray_process_that_left_the_driver_tree(tmp_path):
    """...and removes the instance's temp dir once its processes are dead (a double Ctrl-C can cut the
    driver's own clean-up short: the folder was left in 1 of 8 runs of the test below)."""
    pid_file = tmp_path / "agent.pid"
    marker = tmp_path / "snnsweep-ray-x"
    (marker / "session_latest").mkdir(parents=True)
    subprocess.run([sys.executable, "-c", FAKE_DRIVER, str(marker), str(pid_file)], timeout=60, check=True)
    agent = int(pid_file.read_text())
    try:
        deadline = time.monotonic() + 10
        while alive({agent}) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert alive({agent}) == [], "the orphaned agent outlived the driver"
        while marker.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not marker.exists(), "the instance's temp dir was left behind"
    finally:
        if alive({agent}):
            os.kill(agent, signal.SIGKILL)


def _raylet_started(pid: int) -> bool:
    for child in children(pid):
        try:
            if open(f"/proc/{child}/comm").read().strip() == "raylet":
                return True
        except OSError:
            pass
    return False


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_a_double_ctrl_c_while_ray_starts_exits_130_and_leaves_no_ray_process(seed, ray_tmp, tmp_path):
    """Two SIGINTs 0.15 s apart to the driver's process group (what a terminal's Ctrl-C, twice, does), at a
    seeded moment after the raylet appeared: exit 130, no traceback, and 5 s later no process Ray started."""
    delay = random.Random(seed).uniform(0.0, 1.0)
    proc = subprocess.Popen(cli_argv("grid", "cartpole", "--preset", "smoke", "--workers", "1", folder=tmp_path),
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=default_sigint)
    try:
        deadline = time.monotonic() + 120
        while not _raylet_started(proc.pid):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "Ray did not start"
            time.sleep(0.02)
        time.sleep(delay)
        os.killpg(proc.pid, signal.SIGINT)
        time.sleep(0.15)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    print(f"seed {seed}: SIGINT x2 {delay:.2f} s after the raylet appeared: exit {proc.returncode}")
    assert proc.returncode == 130 and "Traceback" not in err, (proc.returncode, err[-3000:])
    time.sleep(5)
    left = _started_with(f"SNNSWEEP_RAY_TMPDIR={ray_tmp}")  # every process the driver (and so Ray) started
    assert left == set(), [open(f"/proc/{p}/cmdline", "rb").read()[:100] for p in left]
    assert not list(Path(ray_tmp).iterdir()), "Ray's temp dir was left behind"
