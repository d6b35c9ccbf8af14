"""A notice a Ray worker gives while it trains (here: the native update cannot be built, because $CXX
names no compiler) reaches the driver's terminal, once, though Ray does not forward its workers' stderr:
a grid sweep's and an Optuna search's. The real CLI on the embedded local Ray."""
from __future__ import annotations

import os

import pytest

from support.cli import run_cli

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]


NO_COMPILER = "the C++ compiler {cxx} cannot run: No such file or directory"


@pytest.mark.parametrize(("argv", "notice"), [
    (["grid", "cartpole", "--preset", "smoke", "--workers", "2"],  # a grid sweep's workers
     "notice: the native kernels cannot run here ({why}); the update, action selection and environment step run "
     "on the torch path"),
    (["optuna", "pendulum", "--preset", "smoke", "--trials", "2"],  # two trials, each in its own worker
     "notice: the native update cannot run here ({why}); training on the torch path"),
], ids=["grid", "optuna"])
def test_a_notice_inside_a_ray_worker_reaches_the_drivers_terminal_once(argv, notice, tmp_path, ray_tmp) -> None:
    env = {**os.environ, "CXX": str(tmp_path / "no-compiler"), "RAY_USAGE_STATS_ENABLED": "0"}
    out = run_cli(*argv, folder=tmp_path, env=env, timeout=540)
    assert out.returncode == 0, out.stderr[-3000:]
    wanted = notice.format(why=NO_COMPILER.format(cxx=tmp_path / "no-compiler"))
    lines = [ln.strip() for ln in out.stderr.splitlines() if "notice:" in ln]
    assert sum(wanted in ln for ln in lines) == 1, out.stderr[-3000:]
