"""Every number that sets what a trial trains with has an upper bound in snnsweep/params.py, and a value
beyond it (sim_time = 2^31 - 1, a replay of 2^31 - 1 transitions, ...) is one line, exit 2, before anything
trains or is written: in a spec, on the command line, and in the settings the agents validate."""
from __future__ import annotations

from pathlib import Path

import pytest

from snnsweep import params
from support.cli import folder_options, only_line, run_cli_main

pytestmark = pytest.mark.timeout(300)

HUGE = 2**31 - 1


def test_every_swept_and_agent_number_has_an_upper_bound() -> None:
    bounds = {f"grid.{p.name}": p.bound for p in params.PARAMETERS.values() if p.bound is not None}
    bounds |= {f"{algo}.{name}": b for algo, table in params.AGENT.items() for name, b in table.items()}
    unbounded = sorted(name for name, b in bounds.items() if b.high is None)
    assert unbounded == []
    grows = ["grid.sim_time", "dqn.batch_size", "dqn.replay_size", "dqn.episodes", "td3.batch_size",
             "td3.replay_size", "td3.steps", "td3.eval_parallel", "td3.final_eval_episodes"]
    assert all(bounds[name].high < HUGE for name in grows), {n: bounds[n].high for n in grows}


def _grid_spec(tmp_path: Path, extra: str) -> Path:
    path = tmp_path / "huge.toml"
    path.write_text('[sweep]\nname = "huge"\nkind = "grid"\nalgorithm = "dqn"\n\n[agent]\nepisodes = 10\n\n'
                    f'[grid]\nalpha = [0.5]\nthreshold = [0.5]\nencoding = ["one-neuron"]\n{extra}')
    return path


@pytest.mark.parametrize(("extra", "words"), [
    (f"sim_time = [{HUGE}]", f"huge.toml: grid.sim_time = {HUGE} is out of range (allowed: an integer from 2 to 100)"),
    ("sim_time = [5]\n\n[execution]\npopulation_size = 1\n", None),
])
def test_a_grid_with_an_unbounded_sim_time_is_refused_before_anything_is_written(extra, words, tmp_path, capsys):
    spec = _grid_spec(tmp_path, extra)
    if words is None:  # the same spec within the bound validates
        from snnsweep.spec import load_spec

        assert load_spec(spec).name == "huge"
        return
    code, err = run_cli_main(["grid", str(spec), "--executor", "inline", *folder_options(tmp_path)], capsys)
    assert code == 2 and words in only_line(err), err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["huge.toml"]


@pytest.mark.parametrize(("argv", "words"), [
    (["train", "cartpole", "--sim-time", str(HUGE)], f"sim_time must lie in [2, 100] (T steps give T-1 updates), got {HUGE}"),
    (["train", "pendulum", "--sim-time", "101", "--steps", "10"], "sim-time must lie in [2, 100]"),
    (["train", "pendulum", "--replay-size", str(HUGE), "--steps", "10"], "replay-size must lie in [1, 100,000,000]"),
])
def test_train_refuses_an_unbounded_value_before_it_trains(argv, words, tmp_path, capsys):
    code, err = run_cli_main([*argv, "--out", str(tmp_path / "run")], capsys)
    assert code == 2 and words in only_line(err), err
    assert not (tmp_path / "run").exists()
