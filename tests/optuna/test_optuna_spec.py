"""Optuna search specs: the shipped files validate, the space samples what the spec says, bad specs fail clearly."""
from __future__ import annotations

import optuna
import pytest

from snnsweep.errors import UserError
from snnsweep.optuna.space import constants, define_space, n_reports, population_for, trial_plans
from snnsweep.optuna.spec import load_optuna_spec, parse_optuna_spec

ENVS = {"pendulum": "Pendulum-v1", "hopper": "Hopper-v5", "halfcheetah": "HalfCheetah-v5", "ant": "Ant-v5"}

BASE = """
[sweep]
name = "optuna-test"
kind = "optuna"
algorithm = "td3"

[agent]
env = "Pendulum-v1"
steps = 1000
eval_every = 250

[search]
alpha = { low = 0.0, high = 1.0 }
beta = "alpha"
threshold = { low = 0.1, high = 2.0, log = true }
sim_time = { low = 3, high = 10 }
sigma = [0.0, 0.1]
encoding = ["two-neuron", "one-neuron"]
timing = "reference"

[optuna]
trials = 4
seeds = [0, 1]
"""


def with_lines(*lines: str, base: str = BASE) -> str:
    """BASE with `key = value` lines replaced inside their [section] (section.key = value)."""
    text = base
    for line in lines:
        qualified, value = (s.strip() for s in line.split("=", 1))
        section, key = qualified.split(".", 1)
        out, inside, done = [], False, False
        for ln in text.splitlines():
            if ln.startswith("["):
                if inside and not done:
                    out.append(f"{key} = {value}")
                    done = True
                inside = ln.strip() == f"[{section}]"
            if inside and ln.split("=")[0].strip() == key:
                ln, done = f"{key} = {value}", True
            out.append(ln)
        if inside and not done:
            out.append(f"{key} = {value}")
        text = "\n".join(out) + "\n"
    return text


@pytest.mark.parametrize("env", list(ENVS))
@pytest.mark.parametrize("preset", ["paper", "quick", "smoke"])
def test_shipped_specs_validate(env: str, preset: str) -> None:
    spec = load_optuna_spec(env, preset)
    assert spec.kind == "optuna" and spec.algorithm == "td3" and spec.preset == preset
    assert spec.agent["env"] == ENVS[env]
    assert spec.beta_tied and "beta" not in spec.params
    assert spec.params["sim_time"].kind == "int" and spec.params["sim_time"].low >= 3
    assert 0.0 in spec.params["sigma"].choices  # uniform membranes are one of the choices
    settings = population_for(spec, {"alpha": 0.5, "beta": 0.5, "threshold": 1.0, "sim_time": 5, "sigma": 0.1,
                                     "encoding": "two-neuron"}, 0, []).settings
    assert n_reports(settings) >= spec.pruning.grace_evals  # ASHA has something to prune on


def test_paper_preset_keeps_the_paper_budget() -> None:
    spec = load_optuna_spec("hopper")
    assert spec.preset == "paper"
    assert spec.agent["steps"] == 1_000_000 and spec.agent["final_eval_episodes"] == 100
    assert len(spec.seeds) >= 3


def test_space_ties_beta_and_fixes_constants() -> None:
    spec = parse_optuna_spec(BASE)
    study = optuna.create_study(direction="maximize", sampler=optuna.samplers.RandomSampler(seed=3))
    space = define_space(spec)
    for _ in range(5):
        trial = study.ask()
        fixed = space(trial)
        params = {**trial.params, **fixed}
        assert set(trial.params) == {"alpha", "threshold", "sim_time", "sigma", "encoding"}  # timing is fixed
        assert params["beta"] == params["alpha"] and params["timing"] == "reference"
        assert 0.1 <= params["threshold"] <= 2.0 and 3 <= params["sim_time"] <= 10
        plans = trial_plans(spec, params, trial.number)
        assert [p.seed for p in plans] == [0, 1] and {p.index for p in plans} == {trial.number}
        assert {p.variant for p in plans} == {"snn-random" if params["sigma"] > 0 else "snn-uniform"}
        study.tell(trial, 0.0)


def test_independent_beta_is_sampled() -> None:
    spec = parse_optuna_spec(with_lines("search.beta = { low = 0.2, high = 0.4 }"))
    assert not spec.beta_tied and spec.params["beta"].kind == "float"
    assert "beta" not in constants(spec, {"alpha": 0.9})
    trial = optuna.create_study().ask()
    params = {**define_space(spec)(trial), **trial.params}
    assert 0.2 <= params["beta"] <= 0.4


def test_hash_ignores_the_trial_budget_but_not_the_training() -> None:
    spec = parse_optuna_spec(BASE)
    assert parse_optuna_spec(with_lines("optuna.trials = 40", "optuna.concurrency = 7")).spec_hash == spec.spec_hash
    assert spec.with_overrides(trials=99).spec_hash == spec.spec_hash
    assert spec.with_overrides(trials=99).trials == 99
    assert parse_optuna_spec(with_lines("agent.steps = 2000")).spec_hash != spec.spec_hash
    assert parse_optuna_spec(with_lines("optuna.seeds = [0, 1, 2]")).spec_hash != spec.spec_hash


def test_multi_objective_turns_pruning_off() -> None:
    spec = parse_optuna_spec(with_lines('optuna.objectives = ["return", "spikes"]'))
    assert spec.multi_objective and spec.directions == ["maximize", "minimize"]
    assert not spec.pruning.enabled


@pytest.mark.parametrize(
    "lines, message",
    [
        (["search.alpha = { low = 0.0, high = 1.5 }"], "search.alpha = 1.5 is out of range (allowed: a number in [0, 1])"),
        (["search.threshold = -0.5"], "search.threshold = -0.5 is out of range"),
        (["search.sim_time = { low = 1, high = 5 }"], "search.sim_time = 1 is out of range"),
        (["search.alpha = { low = nan, high = 1.0 }"], "search.alpha.low = nan is out of range (allowed: a finite number)"),
        (["search.threshold = [nan]"], "search.threshold = nan is out of range (allowed: a number in [0, 1e+30])"),
        (["search.sigma = [0.0, nan]"], "search.sigma = nan is out of range"),
        (["search.threshold = { low = 0.1, high = inf, log = true }"], "search.threshold.high = inf is out of range"),
        (["agent.actor_lr = nan"], "agent.actor_lr = nan is out of range (allowed: a number in (0, 1e+30])"),
        (["agent.tau = -0.1"], "agent.tau = -0.1 is out of range (allowed: a number in [0, 1])"),
        (["agent.weight_scale = inf"], "agent.weight_scale = inf is out of range"),
        (["agent.exploration_noise = -1.0"], "agent.exploration_noise = -1.0 is out of range"),
        (["optuna.trials = 99999999999"], "optuna.trials = 99999999999 is out of range (allowed: an integer from 1 to 100,000)"),
        (["optuna.seeds = [0, -1]"], "optuna.seeds = -1 is out of range"),
        (["optuna.startup_trials = -1"], "optuna.startup_trials = -1 is out of range (allowed: an integer from 0 to 100,000)"),
        (["search.encoding = [\"three-neuron\"]"], "unknown encoding 'three-neuron'"),
        (["search.alpah = 0.3"], "did you mean 'alpha'"),
        (["search.threshold = { low = 0.0, high = 1.0, log = true }"], "a log range needs low > 0"),
        (["search.sigma = []"], "empty list of choices"),
        (["sweep.kind = \"grid\""], "kind \"optuna\""),
        (["optuna.seeds = [0, 0]"], "repeated seeds"),
        (["optuna.objectives = [\"spikes\"]"], "starting with \"return\""),
        (["optuna.objectives = [\"return\", \"watts\"]"], "unknown objective 'watts'"),
        (["optuna.trials = 0"], "optuna.trials = 0 is out of range"),
        (["agent.sim_time = 5"], "decided per trial"),
        (["agent.eval_every = 1000"], "pruning needs evaluations during training"),
        (["agent.stepz = 5"], "unknown setting 'stepz'"),
        (["agent.env = \"Pendulum-v9\""], "unknown environment"),
    ],
)
def test_bad_specs_fail_with_one_clear_line(lines: list[str], message: str) -> None:
    with pytest.raises(UserError) as err:
        parse_optuna_spec(with_lines(*lines), "optuna-test.toml")
    assert message in str(err.value) and "\n" not in str(err.value)


def test_energy_objective_needs_the_emulator() -> None:
    """Scoring is on by default; an energy objective with scoring switched off is refused in one line."""
    text = with_lines("optuna.objectives = [\"return\", \"energy\"]") + "\n[execution]\nemulator_episodes = 0\n"
    with pytest.raises(UserError, match="needs the emulator") as err:
        parse_optuna_spec(text, "optuna-test.toml")
    assert "\n" not in str(err.value)
    assert parse_optuna_spec(with_lines("optuna.objectives = [\"return\", \"energy\"]")).execution.emulator_episodes == 10


def test_malformed_toml_and_unknown_study() -> None:
    with pytest.raises(UserError, match="malformed TOML"):
        parse_optuna_spec("[sweep\nname=", "x.toml")
    with pytest.raises(UserError, match="unknown study 'hoper'.*did you mean 'hopper'"):
        load_optuna_spec("hoper")
    with pytest.raises(UserError, match="unknown preset 'fast'"):
        load_optuna_spec("pendulum", "fast")
    with pytest.raises(UserError, match=r"^--trials 0 is out of range \(allowed: an integer from 1 to 100,000\)$"):
        parse_optuna_spec(BASE).with_overrides(trials=0)
    with pytest.raises(UserError, match=r"^--trials 100000000000000000000 is out of range"):
        parse_optuna_spec(BASE).with_overrides(trials=10**20)  # was a traceback (SQLite INTEGER overflow)


def test_concurrency_zero_on_the_command_line_is_refused() -> None:
    """The spec's concurrency = 0 means one trial per CPU; on the command line 0 is a mistake (it ran)."""
    assert parse_optuna_spec(with_lines("optuna.concurrency = 0")).concurrency == 0
    with pytest.raises(UserError, match=r"^--concurrency 0 is out of range \(allowed: an integer from 1 to 65,536\)$"):
        parse_optuna_spec(BASE).with_overrides(concurrency=0)
    assert parse_optuna_spec(BASE).with_overrides(concurrency=3).concurrency == 3


def test_a_binary_search_spec_is_one_line(tmp_path) -> None:
    path = tmp_path / "optuna-binary.toml"
    path.write_bytes(bytes(range(128, 256)))
    with pytest.raises(UserError, match=r"is not UTF-8 text \(byte 0: invalid start byte\)"):
        load_optuna_spec(str(path))
