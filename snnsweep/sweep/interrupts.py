"""Ctrl-C and SIGTERM in a driver (a grid sweep's or an Optuna search's): one set of rules for both.

A press stops the run cleanly: the work in flight is given back (trials return to pending, or are
failed as interrupted and replaced), the CLI prints the resume command and exits EXIT_INTERRUPTED.
What must not be cut half-way (ray.init / ray.shutdown: cut there, Ray's core worker can abort the
driver in C++, exit -6, and the resume hint is never said; a trial's end written to two stores) runs
under an `InterruptGuard`: a press there is noted, said, and acted on when the step is done; the
FORCE_PRESSES-th press stops at once.

- `sigterm_as_interrupt()`: `kill` stops a run as Ctrl-C does (the grid's and the search's command);
- `ctrl_c_deferred(stopping)`: a section that a Ctrl-C does not cut (the executors' Ray start and stop);
- `InterruptGuard` and `routed_to(guard)`: the search's driver, where a press stops at once only
  inside Tune's fit (`guard.raising()`) and never inside `guard.section()`.
"""
from __future__ import annotations

import contextlib
import signal
import sys
import threading
from collections.abc import Iterator
from typing import Any

EXIT_INTERRUPTED = 130
FORCE_PRESSES = 3  # the press that stops at once, even inside a section that must not be cut


class Interrupted(Exception):
    """Ctrl-C (or SIGTERM) stopped a run; the database is consistent and the run can be resumed."""

    what = "run"

    def __init__(self, sweep: str, done: int, total: int) -> None:
        super().__init__(f"{self.what} {sweep!r} interrupted after {done}/{total} trials")
        self.sweep, self.done, self.total = sweep, done, total


def sigterm_as_interrupt() -> None:
    """`kill` stops a sweep as cleanly as Ctrl-C does."""

    def handler(signum: int, frame: Any) -> None:  # noqa: ARG001
        raise KeyboardInterrupt

    if signal.getsignal(signal.SIGTERM) in (signal.SIG_DFL, None):
        signal.signal(signal.SIGTERM, handler)


class InterruptGuard:
    """The signal handler of a driver: a press sets `flag` and is counted. It raises KeyboardInterrupt at
    once only while armed (inside `raising()`) and outside every `section()`; pressed inside a section, it
    is raised when the section ends (if still armed). Anywhere else the press is said (`stopping`: what the
    driver finishes first) and left to the caller, which reads `flag`. The FORCE_PRESSES-th press raises
    at once, wherever it comes."""

    def __init__(self, stopping: str, flag: threading.Event | None = None) -> None:
        self.stopping, self.flag = stopping, flag if flag is not None else threading.Event()
        self.depth, self.pending, self.armed, self.presses = 0, False, False, 0

    def interrupt(self, signum: int = signal.SIGINT, frame: Any = None) -> None:  # noqa: ARG002
        self.flag.set()
        self.presses += 1
        if self.presses >= FORCE_PRESSES:
            raise KeyboardInterrupt
        if self.armed and self.presses == 1:
            if self.depth:
                self.pending = True
                return
            raise KeyboardInterrupt
        left = FORCE_PRESSES - self.presses
        print(f"interrupt: {self.stopping} (Ctrl-C {left} more time{'s' if left > 1 else ''} to stop at once)",
              file=sys.stderr)

    @contextlib.contextmanager
    def raising(self) -> Iterator[None]:
        self.armed = True
        try:
            yield
        finally:
            self.armed = False

    @contextlib.contextmanager
    def section(self) -> Iterator[None]:
        self.depth += 1
        try:
            yield
        finally:
            self.depth -= 1
            if not self.depth and self.pending:
                self.pending = False
                if self.armed:
                    raise KeyboardInterrupt


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()  # only the main thread may set handlers


@contextlib.contextmanager
def routed_to(guard: InterruptGuard, signals: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM)) -> Iterator[None]:
    """`signals` go to `guard` inside the block (off the main thread: nothing changes); the handlers
    before it are put back after."""
    if not _main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, guard.interrupt) for sig in signals}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


@contextlib.contextmanager
def ctrl_c_deferred(stopping: str) -> Iterator[None]:
    """Ctrl-C inside the section is raised when the section ends; the FORCE_PRESSES-th press raises at once.

    For what must not be cut half-way: ray.init / ray.shutdown (interrupted there, Ray's core worker can
    abort the driver in C++, "terminate called without an active exception", exit -6, no resume hint;
    1 in 16 double Ctrl-C runs of tests/reliability/test_reliability_signals.py). `stopping` says what the driver
    finishes first. Where SIGINT already has another handler (an Optuna search's guard), that handler
    stays in charge.
    """
    if not _main_thread() or signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        yield  # not ours to change (a thread, an outer section, or SIGINT ignored or handled by the caller)
        return
    guard = InterruptGuard(stopping)  # never armed: every press but the forcing one waits for the end
    with routed_to(guard, (signal.SIGINT,)):
        yield
    if guard.presses:
        raise KeyboardInterrupt
