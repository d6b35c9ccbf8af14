"""Test helper: the processes a test starts (a driver, Ray's processes below it): find, wait for, kill."""
from __future__ import annotations

import os
import signal
import subprocess
import time

from snnsweep.sweep import reaper


def children(root: int) -> set[int]:
    """All descendants of `root` (Ray's gcs, raylet and workers are the driver's descendants)."""
    return set(reaper.descendants(root))


def alive(pids: set[int]) -> list[int]:
    """The pids still running (zombies waiting for their parent count as gone)."""
    out = []
    for pid in pids:
        try:
            if open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0] != "Z":
                out.append(pid)
        except OSError:
            pass
    return out


def kill_leftovers(pids: set[int]) -> None:
    for pid in alive(pids):
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def default_sigint() -> None:
    """preexec_fn: the child starts with SIGINT's default action. A shell runs a background job (`pytest &`,
    a CI step) with SIGINT ignored, the child would inherit that, and a Python child then ignores Ctrl-C."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def wait_for(proc: subprocess.Popen, cond, what: str, timeout: float = 120) -> None:  # noqa: ANN001
    """Until `cond()` holds, while `proc` still runs: fails if it ends first or `timeout` seconds pass."""
    deadline = time.monotonic() + timeout
    while not cond():
        assert proc.poll() is None, f"the driver ended before {what}: {proc.communicate()}"
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def kill(proc: subprocess.Popen) -> None:
    """SIGKILL `proc` and check that the signal is what ended it."""
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
