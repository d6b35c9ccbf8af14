"""Test helper: a throwaway PostgreSQL server on loopback, for the tests that run the sweep service on it.

`PostgresServer` runs Debian's server programs (package `postgresql`; `.ci/run` installs it) from a
fresh data folder, listening on 127.0.0.1 and a free port only, with fsync off (test data), and stops
it with everything it wrote. PostgreSQL refuses to run as root: under root the server runs as the
package's `postgres` user. `fresh_url()` creates an empty database per test.
"""
from __future__ import annotations

import glob
import os
import pwd
import shutil
import subprocess
import tempfile
from pathlib import Path

from support.netutil import free_port


def _program(name: str) -> str | None:
    found = shutil.which(name)
    if found:
        return found
    versions = sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{name}"), key=lambda p: int(Path(p).parts[-3]))
    return versions[-1] if versions else None


INITDB, PG_CTL = _program("initdb"), _program("pg_ctl")
AVAILABLE = INITDB is not None and PG_CTL is not None
USER = "snn"


class PostgresServer:
    def __init__(self) -> None:
        self.root = Path(tempfile.mkdtemp(prefix="snnsweep-pg-", dir="/tmp"))
        self.port = free_port()
        self.as_user: list[str] = []
        if os.geteuid() == 0:
            owner = pwd.getpwnam("postgres")
            os.chown(self.root, owner.pw_uid, owner.pw_gid)
            self.as_user = ["runuser", "-u", "postgres", "--"]
        self.databases = 0

    def _run(self, *args: str) -> None:
        out = subprocess.run([*self.as_user, *args], capture_output=True, text=True, timeout=120)
        if out.returncode != 0:
            raise RuntimeError(f"{Path(args[0]).name} failed: {(out.stderr or out.stdout)[-2000:]}")

    def start(self) -> None:
        data = self.root / "data"
        self._run(INITDB, "-D", str(data), "-U", USER, "--auth=trust", "-E", "UTF8", "--no-sync")
        options = f"-c listen_addresses=127.0.0.1 -p {self.port} -k {self.root} -c fsync=off"
        self._run(PG_CTL, "-D", str(data), "-o", options, "-l", str(self.root / "server.log"), "-w", "start")

    def url(self, database: str = "postgres") -> str:
        return f"postgresql+psycopg://{USER}@127.0.0.1:{self.port}/{database}"

    def fresh_url(self) -> str:
        """A new, empty database on this server."""
        import psycopg

        self.databases += 1
        name = f"t{self.databases}"
        with psycopg.connect(f"host=127.0.0.1 port={self.port} user={USER} dbname=postgres", autocommit=True) as conn:
            conn.execute(f"CREATE DATABASE {name}")
        return self.url(name)

    def stop(self) -> None:
        try:
            self._run(PG_CTL, "-D", str(self.root / "data"), "-m", "immediate", "-w", "stop")
        finally:
            shutil.rmtree(self.root, ignore_errors=True)
