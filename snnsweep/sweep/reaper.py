"""A watchdog for the embedded Ray instance: when the driver dies, its Ray processes die with it.

Ray's head processes (gcs_server, raylet, workers) are the driver's descendants; after the driver is
SIGKILLed some of them (the dashboard and runtime-env agents) linger for a minute or more. The
driver starts this process with a pipe on its stdin; it notes the driver's descendants every half
second, and when the pipe closes (a clean shutdown, or the driver's death) it kills those still
alive, identified by pid and start time so that a reused pid is never hit. It ignores SIGINT: a
Ctrl-C in the terminal reaches it too, and it must outlive the driver.

A descendant can leave the tree before it is noted: after a double Ctrl-C during Ray's start, the
raylet died and the agents it had just started were re-parented to init within the half second,
and outlived the driver for 60-90 s. So the driver also marks every process Ray starts, through an
environment variable they inherit (its value: the instance's own temp dir, `--session-dir`); at the
end the watchdog kills the marked processes too, in rounds until none is left, and then removes that
folder (a second Ctrl-C can cut the driver's own clean-up short).

    python -m snnsweep.sweep.reaper <driver pid> [--session-dir DIR]
"""
from __future__ import annotations

import os
import select
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

POLL_S = 0.5
MARK_ENV = "SNNSWEEP_RAY_SESSION"  # set by snnsweep.sweep.executors.RayExecutor before Ray starts
REAP_ROUNDS = 20  # at most; a round that finds nothing ends the reaping
REAP_PAUSE_S = 0.1  # between rounds: a process that was starting a child when killed has left it by then
SESSION_PREFIX = "snnsweep-ray-"  # the only folders the watchdog removes (RayExecutor's temp dirs)


def _stat(pid: int) -> tuple[int, int] | None:
    """(parent pid, start time) of a process, None if it is gone."""
    try:
        fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return int(fields[1]), int(fields[19])


def _pids() -> list[int]:
    return [int(e) for e in os.listdir("/proc") if e.isdigit()]


def descendants(root: int) -> dict[int, int]:
    """pid -> start time of every descendant of `root`."""
    children: dict[int, list[tuple[int, int]]] = {}
    for pid in _pids():
        st = _stat(pid)
        if st is not None:
            children.setdefault(st[0], []).append((pid, st[1]))
    out: dict[int, int] = {}
    todo = [root]
    while todo:
        for pid, start in children.get(todo.pop(), []):
            if pid not in out:
                out[pid] = start
                todo.append(pid)
    return out


def marked(marker: str) -> dict[int, int]:
    """pid -> start time of every process started with MARK_ENV=marker in its environment (ours only:
    another user's environment cannot be read)."""
    needle = f"{MARK_ENV}={marker}".encode()
    out: dict[int, int] = {}
    for pid in _pids():
        try:
            with open(f"/proc/{pid}/environ", "rb") as f:
                found = needle in f.read().split(b"\0")
        except OSError:
            continue
        st = _stat(pid)
        if found and st is not None:
            out[pid] = st[1]
    return out


def reap(known: dict[int, int]) -> list[int]:
    killed = []
    for pid, start in known.items():
        st = _stat(pid)
        if st is not None and st[1] == start:
            try:
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
            except ProcessLookupError:
                pass
    return killed


def main(driver: int, session_dir: str | None = None) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    me = os.getpid()
    spare = {me, driver}  # a clean shutdown: the driver is alive and waits for us
    known: dict[int, int] = {}
    while True:
        known.update({p: s for p, s in descendants(driver).items() if p != me})
        ready, _, _ = select.select([sys.stdin], [], [], POLL_S)
        if ready and not os.read(sys.stdin.fileno(), 4096):
            break  # EOF: the driver closed the pipe or died
    for _ in range(REAP_ROUNDS):
        found = {**known, **(marked(session_dir) if session_dir else {})}
        killed = reap({p: s for p, s in found.items() if p not in spare})
        known = {}
        if not killed:
            break
        time.sleep(REAP_PAUSE_S)
    if session_dir and Path(session_dir).name.startswith(SESSION_PREFIX):
        shutil.rmtree(session_dir, ignore_errors=True)


def start(driver: int | None = None, session_dir: str | None = None) -> subprocess.Popen:
    """Start the watchdog for this process; close its stdin (stop()) after Ray has shut down."""
    args = [str(driver or os.getpid())] + (["--session-dir", session_dir] if session_dir else [])
    return subprocess.Popen([sys.executable, "-m", "snnsweep.sweep.reaper", *args],
                            stdin=subprocess.PIPE, start_new_session=True)


def stop(proc: subprocess.Popen) -> None:
    """Clean shutdown: the watchdog kills what Ray left behind, then exits."""
    try:
        if proc.stdin is not None:
            proc.stdin.close()
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


if __name__ == "__main__":
    main(int(sys.argv[1]), sys.argv[3] if len(sys.argv) > 3 and sys.argv[2] == "--session-dir" else None)
