"""Fixtures shared by test modules in more than one folder (plain helpers are in support/).

pytest imports this file before any test module and, in its default import mode (prepend), puts its
folder, tests/, on sys.path: that is what makes `from support.cli import run_cli` work from every
test folder. The same mode imports each test file by its bare name, so names stay unique across folders.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import pytest

from snnsweep.results import connect
from support import postgres
from support.processes import children, kill_leftovers


@pytest.fixture
def ray_tmp(monkeypatch):
    """A short private parent dir for the embedded Ray's temp dir; Ray shut down and its processes gone after."""
    d = tempfile.mkdtemp(prefix="snnt-", dir="/tmp")
    monkeypatch.setenv("SNNSWEEP_RAY_TMPDIR", d)
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    yield d
    import ray

    if ray.is_initialized():
        ray.shutdown()
    kill_leftovers(children(os.getpid()) - {os.getpid()})
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture(scope="module")
def postgres_server():
    """A throwaway PostgreSQL server on loopback, one per test module (support/postgres.py); its
    `fresh_url()` is an empty database per test. Modules that use it skip where `postgres.AVAILABLE` is false."""
    s = postgres.PostgresServer()
    try:
        s.start()
        yield s
    finally:
        s.stop()


@pytest.fixture
def empty_db(tmp_path: Path) -> str:
    """The path of an empty results database (the schema only) in the test's folder."""
    path = tmp_path / "r.db"
    connect(str(path)).dispose()
    return str(path)
