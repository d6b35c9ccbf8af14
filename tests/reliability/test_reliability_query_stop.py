"""A `query` that never ends stops: Ctrl-C ends a statement SQLite is inside at once (exit 130), `--timeout`
ends it with one line (exit 2), on SQLite (a progress handler) and on PostgreSQL (statement_timeout).
The real CLI in a child process, on a real SQLite file and a throwaway PostgreSQL server."""
from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from snnsweep.results import connect
from support import postgres
from support.cli import cli_argv, run_cli
from support.processes import default_sigint

pytestmark = pytest.mark.timeout(120)

FOREVER = "WITH RECURSIVE c(x) AS (SELECT 1 UNION ALL SELECT x + 1 FROM c) SELECT count(*) FROM c"  # one long step
TIMEOUT_LINE = "error: query stopped: it ran longer than --timeout 0.5 s (--timeout 0: no limit)"


def _query(*args: str) -> subprocess.Popen:
    return subprocess.Popen(cli_argv("query", *args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=default_sigint)


def _finish(proc: subprocess.Popen, within: float) -> tuple[int, str]:
    try:
        _, err = proc.communicate(timeout=within)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
        pytest.fail(f"query still running after {within} s: {err[-500:]}")
    return proc.returncode, err


def test_the_time_limit_ends_a_runaway_statement_with_one_line(empty_db: str) -> None:
    code, err = _finish(_query(FOREVER, "--db", empty_db, "--timeout", "0.5"), within=50)  # forever without the limit
    assert (code, err.strip()) == (2, TIMEOUT_LINE), err
    from snnsweep.results.queries import QUERY_TIMEOUT_S

    assert QUERY_TIMEOUT_S == 60  # the default when --timeout is not given


def test_ctrl_c_ends_a_statement_sqlite_is_inside_at_once(empty_db: str) -> None:
    proc = _query(FOREVER, "--db", empty_db)
    _wait_until_open(proc, empty_db)
    time.sleep(1.0)  # SQLite is deep inside the statement
    assert proc.poll() is None
    proc.send_signal(signal.SIGINT)
    # 130, not the default time limit's exit 2 (60 s in), and well before it, on however loaded a machine
    code, err = _finish(proc, within=40)
    assert code == 130 and "Traceback" not in err, (code, err)


def _wait_until_open(proc: subprocess.Popen, db: str, within: float = 60) -> None:
    """Until the child has the database open (its imports done: a Ctrl-C before would be an import's)."""
    deadline = time.monotonic() + within
    fds = Path(f"/proc/{proc.pid}/fd")
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            if any(os.readlink(fd) == db for fd in fds.iterdir()):
                return
        except OSError:  # an fd closed while we looked
            pass
        time.sleep(0.05)
    pytest.fail("the query never opened its database")


def test_a_query_within_its_time_limit_and_bad_limits(empty_db: str) -> None:
    ok = run_cli("query", "SELECT 41 + 1 AS x", "--db", empty_db, "--format", "csv", "--timeout", "5", timeout=60)
    assert (ok.returncode, ok.stdout) == (0, "x\n42\n"), ok.stderr
    for bad in ("-1", "nan"):
        out = run_cli("query", "SELECT 1", "--db", empty_db, "--timeout", bad, timeout=60)
        assert out.returncode == 2 and out.stderr.strip().startswith("error: --timeout"), out.stderr


@pytest.mark.skipif(not postgres.AVAILABLE, reason="PostgreSQL's server programs are not installed")
def test_the_time_limit_on_postgresql_is_statement_timeout(postgres_server) -> None:
    url = postgres_server.fresh_url()
    connect(url).dispose()
    code, err = _finish(_query("SELECT pg_sleep(300)", "--db", url, "--timeout", "0.5"), within=60)
    assert (code, err.strip()) == (2, TIMEOUT_LINE), err
    code, err = _finish(_query("SELECT count(*) FROM generate_series(1, 10)", "--db", url, "--format", "csv",
                               "--timeout", "5"), within=30)
    assert code == 0, err
