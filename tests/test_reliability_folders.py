"""The folders a sweep writes into (--storage, its compile cache, --dashboards) are checked before the
database is opened and anything trains: a file, a path through a file or a folder that cannot be written
is one line, exit 2, and nothing is written. Through the console entry point, on real folders."""
from __future__ import annotations

import pytest

from test_reliability import _run_cli_main
from test_reliability_input import _only_line

pytestmark = pytest.mark.timeout(300)

GRID = ["grid", "cartpole", "--preset", "smoke", "--executor", "inline"]


@pytest.mark.parametrize(("option", "value", "words"), [
    ("--storage", "a-file", "--storage 'a-file' cannot be a folder: it is a file"),
    ("--storage", "a-file/checkpoints", "--storage 'a-file/checkpoints' cannot be a folder ('a-file' is a file)"),
    ("--storage", "cache-is-a-file", "--storage's compile cache 'cache-is-a-file/compile-cache' cannot be a folder"),
    ("--dashboards", "a-file", "--dashboards 'a-file' cannot be a folder: it is a file"),
    ("--storage", "/proc/storage", "--storage '/proc/storage': cannot write in '/proc'"),
])
def test_a_folder_that_cannot_be_one_is_refused_before_anything_trains(option, value, words, tmp_path, capsys,
                                                                        monkeypatch):
    monkeypatch.chdir(tmp_path)  # relative folders: the error quotes them whole (echo cuts at 80 characters)
    (tmp_path / "a-file").write_text("not a folder")
    (tmp_path / "cache-is-a-file").mkdir()
    (tmp_path / "cache-is-a-file" / "compile-cache").write_text("")
    before = sorted(tmp_path.rglob("*"))
    others = {"--storage": "st", "--dashboards": "d"} | {option: value}
    argv = [*GRID, "--db", "r.db", *(a for kv in others.items() for a in kv)]
    code, err = _run_cli_main(argv, capsys)
    assert code == 2 and words in _only_line(err), err
    assert sorted(tmp_path.rglob("*")) == before  # no database, no checkpoint or dashboards folder
