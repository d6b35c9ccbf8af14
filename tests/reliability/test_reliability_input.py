"""Bad input: every error path is one line on stderr, exit 2, and
nothing is written; a cluster address that answers nothing fails within seconds.

All through the console entry point (`snnsweep.cli.main`) in this process, on loopback only.
"""
from __future__ import annotations

import hashlib
import socket
import threading
import time
from pathlib import Path

import pytest

from snnsweep.errors import UserError
from snnsweep.results import connect
from snnsweep.results.store import create_or_verify_sweep
from snnsweep.sweep.executors import CONNECT_TIMEOUT_S, check_address
from support.cli import folder_options, only_line, run_cli_main

pytestmark = pytest.mark.timeout(300)

COMMANDS = {  # the three commands that can join a cluster, each on its smoke preset
    "grid": ["grid", "cartpole", "--preset", "smoke"],
    "td3": ["td3", "pendulum", "--preset", "smoke"],
    "optuna": ["optuna", "pendulum", "--preset", "smoke"],
}


def _refused(argv: list[str], tmp_path: Path, capsys) -> tuple[str, float]:  # noqa: ANN001
    """Run `argv` with a database, storage and dashboards under tmp_path: (the one error line, seconds taken);
    asserts exit 2 and that nothing was created."""
    before = sorted(tmp_path.iterdir())
    t = time.monotonic()
    code, err = run_cli_main([*argv, *folder_options(tmp_path)], capsys)
    took = time.monotonic() - t
    assert code == 2, err
    assert sorted(tmp_path.iterdir()) == before, "something was written"
    return only_line(err), took


@pytest.fixture
def silent_port():
    """A loopback TCP port that accepts connections and never says a word (not a Ray GCS)."""
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(64)
    held: list[socket.socket] = []

    def accept() -> None:
        while True:
            try:
                held.append(server.accept()[0])
            except OSError:
                return

    threading.Thread(target=accept, daemon=True).start()
    yield server.getsockname()[1]
    server.close()
    for conn in held:
        conn.close()


# --- 2. a cluster address that answers nothing -------------------------------------------------------
@pytest.mark.parametrize("via", ["--address", "RAY_ADDRESS"])
@pytest.mark.parametrize("command", list(COMMANDS))
def test_an_address_where_nothing_listens_fails_in_seconds_before_anything_is_written(command, via, tmp_path, capsys,
                                                                                       monkeypatch):
    """It retried "Failed to connect to GCS" for ten minutes and more, with the sweep row written and left running."""
    argv = COMMANDS[command]
    if via == "RAY_ADDRESS":
        monkeypatch.setenv("RAY_ADDRESS", "127.0.0.1:1")
    else:
        argv = [*argv, "--address", "127.0.0.1:1"]
    line, took = _refused(argv, tmp_path, capsys)
    assert line == (f"error: cannot join the Ray cluster at '127.0.0.1:1': connection refused "
                    f"(connect timeout {CONNECT_TIMEOUT_S:g} s)")
    assert took < 30, took  # seconds (spec validation included), not minutes


def test_an_address_that_accepts_but_is_no_ray_head_fails_within_the_timeout(silent_port, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("RAY_AUTH_MODE", "token")  # as a cluster user has it (docker/README.md): Ray then waits for ever
    monkeypatch.setenv("RAY_AUTH_TOKEN", "0" * 64)
    line, took = _refused([*COMMANDS["grid"], "--address", f"127.0.0.1:{silent_port}"], tmp_path, capsys)
    assert line == (f"error: cannot join the Ray cluster at '127.0.0.1:{silent_port}': something listens there, but no "
                    f"Ray GCS answered within {CONNECT_TIMEOUT_S:g} s (connect timeout); is it the head's GCS port "
                    "(ray start --head --port)?")
    assert took < CONNECT_TIMEOUT_S + 25, took


@pytest.mark.parametrize("address,message", [
    ("nonsense", "invalid Ray cluster address 'nonsense': expected HOST:PORT of the head's GCS"),
    ("127.0.0.1:99999", "invalid Ray cluster address '127.0.0.1:99999': expected HOST:PORT"),
    ("127.0.0.1:", "invalid Ray cluster address '127.0.0.1:': expected HOST:PORT"),
    ("auto", "cannot join the Ray cluster at 'auto': give the head's HOST:PORT"),
    ("ray://127.0.0.1:1", "cannot join the Ray cluster at 'ray://127.0.0.1:1': Ray Client requires pip package `ray[client]`"),
])
def test_a_malformed_address_is_one_line(address, message):
    with pytest.raises(UserError) as err:
        check_address(address)
    assert str(err.value).startswith(message) and "\n" not in str(err.value), str(err.value)


def test_a_malformed_address_on_the_command_line_writes_nothing(tmp_path, capsys):
    line, _ = _refused([*COMMANDS["optuna"], "--address", "x" * 10_000], tmp_path, capsys)
    assert line.startswith("error: invalid Ray cluster address 'xxxx") and len(line) < 300, line


# --- 4. every error path is one line ------------------------------------------------------------------
@pytest.mark.parametrize("url,message", [
    ("postgres://u@127.0.0.1:1/db", "database URL 'postgres://u@127.0.0.1:1/db': SQLAlchemy has no dialect 'postgres'; "
                                    "for PostgreSQL use postgresql+psycopg://"),
    ("foo://x", "database URL 'foo://x': SQLAlchemy has no dialect 'foo'"),
    ("mysql://u@127.0.0.1:1/db", "database URL 'mysql://u@127.0.0.1:1/db': its driver module 'MySQLdb' is not installed"),
])
@pytest.mark.parametrize("command", [["sweeps"], ["query", "SELECT 1"], ["grid", "cartpole", "--preset", "smoke"]])
def test_a_database_url_whose_dialect_is_missing_is_one_line(command, url, message, tmp_path, capsys):
    code, err = run_cli_main([*command, "--db", url], capsys)
    assert code == 2 and only_line(err).startswith(f"error: {message}"), err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("argv,message", [
    (["optuna", "pendulum", "--preset", "smoke", "--trials", "99999999999999999999"],
     "--trials 99999999999999999999 is out of range (allowed: an integer from 1 to 100,000)"),
    (["optuna", "pendulum", "--preset", "smoke", "--concurrency", "0"],
     "--concurrency 0 is out of range (allowed: an integer from 1 to 65,536)"),
    (["grid", "cartpole", "--preset", "smoke", "--workers", "0"], "--workers 0 is out of range"),
    (["td3", "pendulum", "--preset", "smoke", "--workers", "99999999999999999999"],
     "--workers 99999999999999999999 is out of range (allowed: an integer from 1 to 65,536)"),
    (["grid", "cartpole", "--preset", "smoke", "--name", ""], "invalid sweep name ''"),
    (["optuna", "pendulum", "--preset", "smoke", "--name", ""], "invalid sweep name ''"),
    (["grid", "cartpole", "--preset", "smoke", "--device", "gpu0"], "unknown --device 'gpu0': expected cpu, cuda or cuda:N"),
    (["optuna", "pendulum", "--preset", "smoke", "--device", "tpu"], "unknown --device 'tpu'"),
    (["grid", "cartpole", "--preset", "smoke", "--executor", "x" * 10_000], "unknown --executor 'xxxxxxxx"),
])
def test_options_out_of_range_are_refused_before_anything_is_written(argv, message, tmp_path, capsys):
    line, _ = _refused(argv, tmp_path, capsys)
    assert line.startswith(f"error: {message}") and len(line) < 300, line


def test_a_cuda_device_where_there_is_none_is_refused_at_the_start(tmp_path, capsys):
    """Each trial trained and failed ("Found no NVIDIA driver") instead."""
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA device")
    for argv in (COMMANDS["grid"], COMMANDS["optuna"]):
        line, _ = _refused([*argv, "--device", "cuda"], tmp_path, capsys)
        assert line.startswith("error: --device 'cuda': this machine has no CUDA device"), line


@pytest.mark.parametrize("argv,message", [
    (["emulate", "99999999999999999999"], "trial id = 99999999999999999999 is out of range"),  # was OverflowError
    (["emulate", "1", "--episodes", "99999999999999999999"], "--episodes 99999999999999999999 is out of range"),  # hung
    (["emulate", "0"], "trial id = 0 is out of range (allowed: an integer from 1 to 2,147,483,647)"),
    (["serve", "--port", "99999"], "--port 99999 is out of range (allowed: an integer from 0 to 65,535)"),  # was OverflowError
    (["results", "s", "--top", "-5"], "--top -5 is out of range (allowed: an integer from 1 to 1,000,000)"),  # said "no completed trials"
])
def test_numbers_out_of_range_for_an_option_or_an_id_are_one_line(argv, message, tmp_path, capsys):
    code, err = run_cli_main([*argv, *(["--db", str(tmp_path / "r.db")] if argv[0] == "emulate" else [])], capsys)
    assert code == 2 and only_line(err).startswith(f"error: {message}"), err


def test_a_refusal_after_the_spec_loads_is_one_line(tmp_path, capsys):
    """A sweep of the same name with another spec: the refusal came after a two-line header."""
    engine = connect(str(tmp_path / "r.db"))
    create_or_verify_sweep(engine, name="cartpole-grid-smoke", kind="grid", algorithm="dqn", preset="smoke", spec_path="",
                           spec_toml="", spec_json={}, spec_hash=hashlib.sha256(b"other").hexdigest(), trials=[])
    engine.dispose()
    code, err = run_cli_main([*COMMANDS["grid"], "--executor", "inline", *folder_options(tmp_path)], capsys)
    assert code == 2
    assert only_line(err).startswith("error: a sweep named 'cartpole-grid-smoke' already exists with a different spec")
    assert not (tmp_path / "st").exists() and not (tmp_path / "dash").exists()


def test_a_long_sweep_name_comes_back_cut(tmp_path, capsys):
    line, _ = _refused([*COMMANDS["grid"], "--name", "n" * 10_000], tmp_path, capsys)
    assert line.startswith("error: invalid sweep name 'nnnn") and "(10,002 characters)" in line and len(line) < 300
