"""Ctrl-C and SIGTERM in a driver (snnsweep.sweep.interrupts): the guard's rules, and real signals
through `routed_to` and `ctrl_c_deferred` (the end-to-end runs are in test_reliability_signals.py,
test_sweep_e2e.py and test_optuna_search.py)."""
from __future__ import annotations

import signal
import threading

import pytest

from snnsweep.sweep.interrupts import FORCE_PRESSES, InterruptGuard, ctrl_c_deferred, routed_to


@pytest.fixture(autouse=True)
def default_sigint():
    """Ctrl-C's default action, as in a terminal: a test run started as a background job inherits SIGINT
    ignored, which the deferred sections rightly leave alone (not theirs to change)."""
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, before)


def _press(signum: int = signal.SIGINT) -> None:
    """A real signal to this (the main) thread; raise_signal runs its Python handler before it returns."""
    signal.raise_signal(signum)


def test_ctrl_c_waits_for_the_end_of_a_guarded_section() -> None:
    guard = InterruptGuard("stopping", threading.Event())
    steps = []
    with guard.raising():  # inside Tune's fit
        with pytest.raises(KeyboardInterrupt):
            with guard.section():
                guard.interrupt()  # what the signal handler calls: inside a section it only takes note
                steps.append("study told")
                with guard.section():
                    steps.append("rows written")
                steps.append("section ends")  # the inner end does not raise: the outer section is still open
    assert steps == ["study told", "rows written", "section ends"] and guard.flag.is_set()
    assert (guard.depth, guard.pending) == (0, False)
    guard.interrupt()  # a second press (the search already stopping): noted, it waits
    with pytest.raises(KeyboardInterrupt):
        guard.interrupt()  # the third: at once


def test_ctrl_c_stops_at_once_only_inside_tunes_fit() -> None:
    armed = InterruptGuard("stopping", threading.Event())
    with armed.raising(), pytest.raises(KeyboardInterrupt):
        armed.interrupt()  # inside fit, outside a section: at once
    assert armed.flag.is_set() and not armed.armed
    stopping = InterruptGuard("stopping", threading.Event())
    stopping.interrupt()  # Ray starting or stopping, the study being settled: noted, the step finishes
    assert stopping.flag.is_set()
    with stopping.raising():
        stopping.interrupt()  # the search is already stopping: a second press waits too
    with pytest.raises(KeyboardInterrupt):
        stopping.interrupt()  # the third stops at once


def test_ctrl_c_inside_a_deferred_section_is_raised_when_it_ends(capfd: pytest.CaptureFixture[str]) -> None:
    steps = []
    with pytest.raises(KeyboardInterrupt):
        with ctrl_c_deferred("stopping once Ray has started or stopped"):
            _press()
            steps.append("ray.init returned")  # the press did not cut the section
            _press()
            steps.append("still running")
    assert steps == ["ray.init returned", "still running"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the handler before it is back
    err = capfd.readouterr().err.splitlines()
    assert err == ["interrupt: stopping once Ray has started or stopped (Ctrl-C 2 more times to stop at once)",
                   "interrupt: stopping once Ray has started or stopped (Ctrl-C 1 more time to stop at once)"]


def test_the_third_press_stops_a_deferred_section_at_once() -> None:
    steps = []
    with pytest.raises(KeyboardInterrupt):
        with ctrl_c_deferred("stopping"):
            for n in range(FORCE_PRESSES):
                _press()
                steps.append(n)
    assert steps == [0, 1] and signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_a_section_without_a_press_ends_quietly_and_leaves_another_handler_in_charge() -> None:
    with ctrl_c_deferred("stopping"):
        pass
    guard = InterruptGuard("stopping")
    with routed_to(guard):
        with ctrl_c_deferred("stopping"):  # SIGINT is the guard's: the section leaves it so
            assert signal.getsignal(signal.SIGINT) == guard.interrupt
            _press()
        assert guard.presses == 1 and guard.flag.is_set()
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_sigterm_reaches_the_guard_as_ctrl_c_does() -> None:
    before = signal.getsignal(signal.SIGTERM)
    guard = InterruptGuard("stopping")
    with routed_to(guard):
        _press(signal.SIGTERM)
        assert guard.flag.is_set() and guard.presses == 1
        with guard.raising(), pytest.raises(KeyboardInterrupt):
            _press(signal.SIGTERM)  # armed, the second press: the search is stopping, it waits...
            _press(signal.SIGTERM)  # ...and the third stops at once
    assert signal.getsignal(signal.SIGTERM) == before
