"""The sweep service on PostgreSQL (`--db postgresql+psycopg://...`): a real server on loopback.

What SQLite-based tests prove about storing, resuming, querying read-only, rendering and the Optuna
study is checked here again on PostgreSQL, against the same run stored in SQLite where values matter.
"""
from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pandas as pd
import pytest

from snnsweep.results import connect, load_trials
from support import postgres
from support.cli import cli_argv, run_cli
from support.grid_specs import grid_spec
from support.optuna_cases import interrupted_trials_case

pytestmark = [
    pytest.mark.skipif(not postgres.AVAILABLE,
                       reason="PostgreSQL's server programs are not installed (.ci/run installs Debian's postgresql)"),
    pytest.mark.timeout(300),
]
SMOKE = "cartpole-grid-smoke"


def _trials(url: str):  # noqa: ANN202
    engine = connect(url)
    try:
        return load_trials(engine, SMOKE).set_index("key").sort_index()
    finally:
        engine.dispose()


def test_a_grid_on_postgresql_stores_what_sqlite_stores_resumes_queries_and_renders(postgres_server,
                                                                                     tmp_path: Path) -> None:
    pg, lite = postgres_server.fresh_url(), f"sqlite:///{tmp_path / 'r.db'}"
    for url, folder in ((pg, tmp_path / "pg"), (lite, tmp_path / "lite")):
        run = run_cli("grid", "cartpole", "--preset", "smoke", "--executor", "inline", "--db", url,
                      "--storage", str(folder), "--dashboards", str(folder / "dash"), timeout=240)
        assert run.returncode == 0, run.stderr[-3000:]

    on_pg, on_lite = _trials(pg), _trials(lite)
    assert list(on_pg.index) == list(on_lite.index) and len(on_pg) == 4
    assert (on_pg.status == "completed").all()
    for key in on_pg.index:  # the same seeded training, stored through either backend, reads back equal
        a, b = on_pg.loc[key], on_lite.loc[key]
        assert list(a.returns) == list(b.returns) and len(a.returns) == 12
        assert list(a.firing_rates) == list(b.firing_rates)
        assert a.checkpoint_sha256 == b.checkpoint_sha256
        assert (pd.isna(a.metric) and pd.isna(b.metric)) or a.metric == b.metric

    again = run_cli("grid", "cartpole", "--preset", "smoke", "--executor", "inline", "--db", pg,
                    "--storage", str(tmp_path / "pg"), "--dashboards", str(tmp_path / "pg" / "dash"), timeout=240)
    assert again.returncode == 0 and "(0 trained now)" in again.stdout, again.stdout[-2000:]

    count = "SELECT count(*) AS n FROM snn_trials WHERE status = 'completed'"
    shown = run_cli("query", count, "--format", "json", "--db", pg, timeout=240)
    assert shown.returncode == 0 and json.loads(shown.stdout) == [{"n": 4}], shown.stderr
    refused = run_cli("query", "DELETE FROM snn_trials", "--db", pg, timeout=240)
    lines = [ln for ln in refused.stderr.splitlines() if ln.strip()]
    assert refused.returncode == 2 and len(lines) == 1, refused.stderr
    assert lines[0].startswith("error: query refused: the results database is opened read-only")
    assert json.loads(run_cli("query", count, "--format", "json", "--db", pg, timeout=240).stdout) == [{"n": 4}]

    report = run_cli("report", SMOKE, "--db", pg, "--out", str(tmp_path / "site"), timeout=240)
    assert report.returncode == 0, report.stderr[-2000:]
    page = (tmp_path / "site" / SMOKE / "index.html").read_text()
    from_lite = (tmp_path / "lite" / "dash" / SMOKE / "index.html").read_text()  # the grid command rendered it
    # 12-episode smoke trials have no 100-episode metric: the page says so instead of "no trials yet"
    for html in (page, from_lite):
        assert "No completed trials yet" not in html and "needs at least 100 episodes" in html
    assert page.count("Plotly.newPlot") == from_lite.count("Plotly.newPlot") >= 1


def test_a_missing_postgresql_database_is_one_clear_line(postgres_server) -> None:
    out = run_cli("sweeps", "--db", postgres_server.url("no_such_db"), timeout=240)
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert out.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: cannot open database"), out.stderr
    assert 'database "no_such_db" does not exist' in lines[0]


def test_the_optuna_study_and_our_rows_after_stopped_drivers_on_postgresql(postgres_server) -> None:
    interrupted_trials_case(postgres_server.fresh_url())


def _statuses(url: str) -> dict[str, int]:
    from sqlalchemy import create_engine, text

    engine = create_engine(url)
    try:
        with engine.connect() as conn:
            return dict(conn.execute(text("SELECT status, count(*) FROM snn_trials GROUP BY status")).all())
    except Exception:  # the driver has not created the tables yet
        return {}
    finally:
        engine.dispose()


@pytest.mark.slow
def test_a_driver_sigkilled_mid_sweep_on_postgresql_resumes_without_loss(postgres_server, tmp_path: Path) -> None:
    """SIGKILL the driver (Ray sweep) once a trial has its result; `resume` takes the dead driver's
    claim over and trains the rest; nothing recorded before the kill changes, nothing is duplicated."""
    import signal
    import time

    url = postgres_server.fresh_url()
    spec = tmp_path / "kill.toml"
    # 200 episodes: about a second a trial, so the kill (within a 0.2 s poll of the first result) lands
    # before the other three finish (at 40 a trial took ~0.3 s with the native step)
    spec.write_text(grid_spec("kill-pg", [0.4, 0.6, 0.8, 1.0], episodes=200))
    common = ["--db", url, "--storage", str(tmp_path / "st"), "--dashboards", str(tmp_path / "dash")]
    proc = subprocess.Popen(cli_argv("grid", str(spec), "--workers", "2", *common), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 150
        while _statuses(url).get("completed", 0) < 1:
            assert proc.poll() is None, proc.communicate()[1][-3000:]
            assert time.monotonic() < deadline, "no trial finished in time"
            time.sleep(0.2)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    engine = connect(url)
    try:
        before = load_trials(engine, "kill-pg")
    finally:
        engine.dispose()
    done = before[before.status == "completed"].set_index("key")
    assert 1 <= len(done) < 4, before.status.tolist()

    resumed = run_cli("resume", "kill-pg", *common, timeout=240)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    engine = connect(url)
    try:
        after = load_trials(engine, "kill-pg")
    finally:
        engine.dispose()
    assert len(after) == 4 and after.key.is_unique and (after.status == "completed").all()
    kept = after.set_index("key").loc[done.index]
    for key in done.index:
        assert list(kept.loc[key].returns) == list(done.loc[key].returns)
        assert kept.loc[key].checkpoint_sha256 == done.loc[key].checkpoint_sha256
        assert kept.loc[key].finished_at == done.loc[key].finished_at
