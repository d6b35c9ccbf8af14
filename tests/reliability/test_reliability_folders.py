"""The folders a sweep writes into (--storage, its compile cache, --dashboards) are checked before the
database is opened and anything trains: a file, a path through a file or a folder that cannot be written
is one line, exit 2, and nothing is written. Through the console entry point, on real folders."""
from __future__ import annotations

import pytest

from support.cli import cli_argv, only_line, run_cli_main
from support.databases import trial_statuses
from support.grid_specs import RESUME_SPEC
from support.processes import default_sigint

pytestmark = pytest.mark.timeout(300)

COMMANDS = {"grid": ["grid", "cartpole", "--preset", "smoke", "--executor", "inline"],
            "optuna": ["optuna", "pendulum", "--preset", "smoke"]}


@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize(("option", "value", "words"), [
    ("--storage", "a-file", "--storage 'a-file' cannot be a folder: it is a file"),
    ("--storage", "a-file/checkpoints", "--storage 'a-file/checkpoints' cannot be a folder ('a-file' is a file)"),
    ("--storage", "cache-is-a-file", "--storage's compile cache 'cache-is-a-file/compile-cache' cannot be a folder"),
    ("--dashboards", "a-file", "--dashboards 'a-file' cannot be a folder: it is a file"),
    ("--storage", "/proc/storage", "--storage '/proc/storage': cannot write in '/proc'"),
])
def test_a_folder_that_cannot_be_one_is_refused_before_anything_trains(command, option, value, words, tmp_path, capsys,
                                                                        monkeypatch):
    monkeypatch.chdir(tmp_path)  # relative folders: the error quotes them whole (echo cuts at 80 characters)
    (tmp_path / "a-file").write_text("not a folder")
    (tmp_path / "cache-is-a-file").mkdir()
    (tmp_path / "cache-is-a-file" / "compile-cache").write_text("")
    before = sorted(tmp_path.rglob("*"))
    others = {"--storage": "st", "--dashboards": "d"} | {option: value}
    argv = [*COMMANDS[command], "--db", "r.db", *(a for kv in others.items() for a in kv)]
    code, err = run_cli_main(argv, capsys)
    assert code == 2 and words in only_line(err), err
    assert sorted(tmp_path.rglob("*")) == before  # no database, no checkpoint or dashboards folder


@pytest.mark.slow
def test_the_resume_hint_after_sigterm_names_every_folder_and_option_the_command_was_given(tmp_path):
    import shlex
    import signal
    import subprocess
    import time

    (tmp_path / "resume-test.toml").write_text(RESUME_SPEC)
    given = ["--db", str(tmp_path / "r.db"), "--storage", str(tmp_path / "st"), "--dashboards", str(tmp_path / "my dash"),
             "--executor", "inline", "--population-size", "1", "--no-compile"]
    proc = subprocess.Popen(cli_argv("grid", str(tmp_path / "resume-test.toml"), *given), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=default_sigint)
    deadline = time.monotonic() + 200
    while (trial_statuses(tmp_path / "r.db").get("completed", 0) < 1 and proc.poll() is None
           and time.monotonic() < deadline):
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)  # (the timeout marker ends the test if the driver ignores it)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    hint = [ln for ln in err.splitlines() if ln.startswith("resume with: ")]
    assert hint == ["resume with: " + shlex.join(["snnsweep", "resume", "resume-test", *given])], err
