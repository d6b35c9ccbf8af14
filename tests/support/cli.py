"""Test helper: the console entry point as the tests run it.

`run_cli` runs `snnsweep ARGS` in a subprocess, as a user's shell does (returns the CompletedProcess);
`cli_argv` builds the same command line for a test that starts it with Popen (to signal or watch it);
`run_cli_main` runs it in this process (exit code, stderr), for refusals that must be fast or must
run under another pid than a driver the test started. `folder=` gives a command its database,
storage and dashboards folder inside one test folder.
"""
from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

SNNSWEEP = [sys.executable, "-m", "snnsweep.cli"]


def folder_options(folder: Path) -> list[str]:
    """A command's database, storage and dashboards folder, all inside `folder`."""
    return ["--db", str(folder / "r.db"), "--storage", str(folder / "st"), "--dashboards", str(folder / "dash")]


def cli_argv(*args: str, folder: Path | None = None) -> list[str]:
    """`snnsweep ARGS`, followed by `folder_options(folder)` when a folder is given."""
    return [*SNNSWEEP, *args, *(folder_options(folder) if folder is not None else [])]


def run_cli(*args: str, folder: Path | None = None, timeout: float = 120, **popen) -> subprocess.CompletedProcess:
    """`snnsweep ARGS` in a subprocess, output captured as text; `popen` passes cwd=, env=, ... on."""
    return subprocess.run(cli_argv(*args, folder=folder), capture_output=True, text=True, timeout=timeout, **popen)


def run_cli_main(argv: list[str], capsys) -> tuple[int, str]:  # noqa: ANN001
    """The console entry point in this process: (exit code, stderr)."""
    from snnsweep import cli

    old, handler = sys.argv, signal.getsignal(signal.SIGINT)
    sys.argv = ["snnsweep", *argv]
    try:
        cli.main()
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    finally:
        sys.argv = old
        signal.signal(signal.SIGINT, handler)  # main() ignores Ctrl-C once its command ended: not pytest's
    return code, capsys.readouterr().err


def only_line(err: str) -> str:
    """The one line of `err`, which must be an error line and all the command printed."""
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in err, err
    return lines[0]


def last_error_line(stderr: str) -> str:
    """The last line of `stderr`, which must be an error line (progress may come before it), no traceback."""
    lines = [ln for ln in stderr.strip().splitlines() if ln.strip()]
    assert len(lines) >= 1 and lines[-1].startswith("error: ") and "Traceback" not in stderr, stderr
    return lines[-1]
