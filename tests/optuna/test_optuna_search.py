"""A real Optuna search end to end: `snnsweep optuna pendulum --preset smoke` on an embedded Ray (Tune, TPE, ASHA)
into a real SQLite file, interrupted with SIGINT, resumed, read back with the Optuna API and served by
optuna-dashboard over loopback."""
from __future__ import annotations

import hashlib
import json
import os
import shlex
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState
from sqlalchemy import create_engine, select
from sqlalchemy.orm import Session

from snnsweep.optuna.study import INTERRUPTED
from snnsweep.results.schema import Trial
from support.cli import cli_argv, run_cli
from support.netutil import free_port

STUDY = "optuna-pendulum-smoke"


def _study(url: str) -> optuna.Study:
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna.load_study(study_name=STUDY, storage=url)


def _finished(study: optuna.Study) -> list[optuna.trial.FrozenTrial]:
    return [t for t in study.get_trials() if t.state in (TrialState.COMPLETE, TrialState.PRUNED)
            or (t.state == TrialState.FAIL and not t.user_attrs.get(INTERRUPTED))]


def _wait_for_a_finished_trial(proc: subprocess.Popen, url: str, timeout: float, poll: float) -> None:
    """Until the study has a finished trial, while `proc` (the search) still runs: it must still be running."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        time.sleep(poll)
        try:
            if _finished(_study(url)):
                break
        except Exception:  # the study or the file does not exist yet
            continue
    assert proc.poll() is None, f"the search ended before it could be interrupted:\n{proc.communicate()[1][-2000:]}"


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_smoke_search_prunes_resumes_and_opens_in_optuna_dashboard(tmp_path: Path) -> None:
    db = tmp_path / "results.db"
    url = f"sqlite:///{db}"
    common = ["--db", str(db), "--storage", str(tmp_path / "storage")]
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "COLUMNS": "200"}

    # 1. start the search (5 trials) and interrupt it with SIGINT once a trial has finished. Not later: pruned
    # trials end within a second of each other, and a poll of the study can take seconds on a loaded machine,
    # so at "two finished" the search had already finished all five in 2 of 40 loop runs (exit 0, no resume)
    first = subprocess.Popen(cli_argv("optuna", "pendulum", "--preset", "smoke", *common, "--dashboards",
                                      str(tmp_path / "d")),
                             env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for_a_finished_trial(first, url, timeout=300, poll=0.5)
    first.send_signal(signal.SIGINT)
    _, err = first.communicate(timeout=120)
    assert first.returncode == 130, err[-3000:]
    hint = shlex.join(["snnsweep", "resume", STUDY, *common, "--dashboards", str(tmp_path / "d")])
    assert f"resume with: {hint}" in err, err[-3000:]  # the folders this search was given, --dashboards too

    study = _study(url)
    before = {t.number: (t.state, t.values, t.params, t.datetime_complete) for t in _finished(study)}
    assert 1 <= len(before) < 5
    assert not [t for t in study.get_trials() if t.state in (TrialState.RUNNING, TrialState.WAITING)]
    assert all(t.user_attrs.get(INTERRUPTED) for t in study.get_trials() if t.state == TrialState.FAIL)

    # 2. resume: only the missing trials run, the finished ones stay as they were
    done = run_cli("resume", STUDY, *common, "--dashboards", str(tmp_path / "d"), env=env, timeout=400)
    assert done.returncode == 0, done.stderr[-3000:]
    study = _study(url)
    finished = _finished(study)
    assert len(finished) == 5
    assert {t.number: (t.state, t.values, t.params, t.datetime_complete) for t in finished if t.number in before} == before
    params = [tuple(sorted(t.params.items())) for t in finished]
    assert len(set(params)) == len(params)  # a resumed sampler does not replay the first run's draws

    # 3. ASHA pruned some trials, and pruned trials stopped early
    pruned = [t for t in finished if t.state == TrialState.PRUNED]
    complete = [t for t in finished if t.state == TrialState.COMPLETE]
    assert pruned and complete, [t.state for t in finished]
    full = max(len(t.intermediate_values) for t in complete)
    assert all(len(t.intermediate_values) < full + 1 for t in pruned)
    assert all(max(t.intermediate_values) < 400 for t in pruned)  # stopped before the 400-step budget

    # 4. our rows link to the Optuna trials both ways, and completed rows carry their results
    engine = create_engine(url)
    with Session(engine) as s:
        for t in finished:
            rows = s.scalars(select(Trial).where(Trial.index == t.number, Trial.status != "failed")).all()
            assert sorted(r.id for r in rows) == sorted(t.user_attrs["snn_trial_ids"])
            assert all(r.extra["optuna_trial"] == t.number and r.alpha == pytest.approx(t.params["alpha"]) for r in rows)
            assert all(r.beta == r.alpha for r in rows)  # tied in the spec
            seen = [(t.number, t.state.name, r.status, r.error, r.checkpoint_path) for r in rows]
            if t.state == TrialState.COMPLETE:
                assert all(r.status == "completed" for r in rows), seen
                assert t.value == pytest.approx(sum(r.metric for r in rows) / len(rows))
                for r in rows:
                    assert hashlib.sha256(Path(r.checkpoint_path).read_bytes()).hexdigest() == r.checkpoint_sha256
            else:
                assert all(r.status == "pruned" and r.checkpoint_path is None for r in rows), seen
    engine.dispose()

    # 5. `results` shows the study
    shown = run_cli("results", STUDY, "--db", str(db), env=env, timeout=120)
    assert shown.returncode == 0 and "best trial" in shown.stdout and " pruned, " in shown.stdout, shown.stderr

    # 6. optuna-dashboard lists the study (loopback only)
    port = free_port()
    dash = subprocess.Popen([str(Path(sys.executable).parent / "optuna-dashboard"), url, "--host", "127.0.0.1",
                             "--port", str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        body = None
        for _ in range(60):
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/studies", timeout=2) as resp:
                    body = json.load(resp)
                break
            except OSError:
                time.sleep(0.5)
        assert body is not None, "optuna-dashboard did not answer"
        assert [s["study_name"] for s in body["study_summaries"]] == [STUDY]
    finally:
        dash.terminate()
        dash.wait(timeout=30)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_second_ctrl_c_while_ray_stops_still_settles_the_study_and_says_how_to_resume(tmp_path: Path) -> None:
    """Ctrl-C once a trial has finished, again 0.5 s later: Ray takes seconds to stop, so the second press
    lands while it stops (the first can too, when Tune has just returned). It used to escape the search's
    bookkeeping: exit 130 with no resume hint, trials left RUNNING, the sweep released as failed. Now only
    a press inside Tune's fit stops at once; anywhere else it waits for Ray and the study (InterruptGuard)."""
    from snnsweep.results.schema import Sweep

    db = tmp_path / "results.db"
    url = f"sqlite:///{db}"
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "COLUMNS": "200"}
    proc = subprocess.Popen(cli_argv("optuna", "pendulum", "--preset", "smoke", "--db", str(db), "--storage",
                                     str(tmp_path / "storage"), "--dashboards", str(tmp_path / "d")),
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_a_finished_trial(proc, url, timeout=240, poll=0.3)
        proc.send_signal(signal.SIGINT)
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130 and "Traceback" not in err, err[-3000:]
    assert f"resume with: snnsweep resume {STUDY}" in err, err[-3000:]
    study = _study(url)
    assert 1 <= len(_finished(study)) < 5
    assert not [t.number for t in study.get_trials() if t.state in (TrialState.RUNNING, TrialState.WAITING)]
    engine = create_engine(url)
    with Session(engine) as s:
        assert s.scalars(select(Sweep.status).where(Sweep.name == STUDY)).one() == "interrupted"
        assert not s.scalars(select(Trial.id).where(Trial.status.in_(("pending", "running")))).all()
    engine.dispose()
