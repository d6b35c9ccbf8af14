"""Sweep specs: the shipped studies expand to the paper's grids; bad specs fail with one clear line."""
from __future__ import annotations

import time

import pytest

from snnsweep.errors import UserError
from snnsweep.spec import available_specs, find_spec, load_spec, parse_spec, sweeps_dir
from snnsweep.sweep.grid import expand
from support.cli import run_cli
from support.paths import REPO

GOOD = """
[sweep]
name = "t"
kind = "grid"
algorithm = "dqn"
[agent]
env_id = "CartPole-v0"
episodes = 5
[grid]
alpha = [0.5]
beta = "alpha"
threshold = [0.5]
sim_time = [3]
encoding = ["one-neuron"]
seed = [0]
"""


def _bad(old: str, new: str) -> str:
    assert old in GOOD
    return GOOD.replace(old, new)


def test_paper_grid_is_the_papers_study():
    spec = load_spec(find_spec("cartpole", "grid"))
    assert spec.preset == "paper" and spec.agent["env_id"] == "CartPole-v0" and spec.agent["episodes"] == 1000
    plans = expand(spec)
    assert len(plans) == 11 * 11 * 8 * 2
    tenths = [round(0.1 * i, 1) for i in range(11)]
    assert sorted({p.alpha for p in plans}) == tenths
    assert sorted({p.threshold for p in plans}) == tenths
    assert all(p.alpha == p.beta for p in plans)
    assert sorted({p.sim_time for p in plans}) == list(range(3, 11))
    assert {p.encoding for p in plans} == {"one-neuron", "two-neuron"}
    assert {p.seed for p in plans} == {0} and {p.sigma for p in plans} == {0.0}
    assert len({p.key for p in plans}) == len(plans)


def test_quick_and_smoke_presets():
    quick = load_spec(find_spec("cartpole", "grid"), "quick")
    assert set(quick.axes["timing"]) == {"reference", "chip"}  # emulator retention: trained with both timings
    assert quick.execution.emulator_episodes > 0
    smoke = expand(load_spec(find_spec("cartpole", "grid"), "smoke"))
    assert 1 <= len(smoke) <= 8
    assert len({load_spec(find_spec("cartpole", "grid"), p).spec_hash for p in ("paper", "quick", "smoke")}) == 3


@pytest.mark.parametrize("env,table2", [
    ("pendulum", (0.5, 0.5, 1.0)), ("hopper", (0.5, 0.5, 2.0)), ("halfcheetah", (0.3, 0.3, 0.8)), ("ant", (0.5, 0.5, 2.5)),
])
def test_td3_specs_follow_table2(env, table2):
    spec = load_spec(find_spec(env, "td3"))
    assert spec.agent["steps"] == 1_000_000
    plans = expand(spec)
    by_variant = {v: [p for p in plans if p.variant == v] for v in ("ann", "snn-uniform", "snn-random")}
    assert all(sorted(p.seed for p in ps) == [0, 1, 2, 3, 4] for ps in by_variant.values())
    assert len(plans) == 15
    assert all(p.alpha is None and p.sim_time is None for p in by_variant["ann"])
    for v, sigma in (("snn-uniform", 0.0), ("snn-random", 0.1)):
        assert {(p.alpha, p.beta, p.threshold, p.sigma, p.sim_time, p.encoding) for p in by_variant[v]} == {
            (*table2, sigma, 5, "two-neuron")}


def test_every_shipped_spec_and_preset_validates():
    import itertools

    assert set(available_specs()) >= {"cartpole-grid", "td3-pendulum", "td3-hopper", "td3-halfcheetah", "td3-ant"}
    for stem in [s for s in available_specs() if s.endswith("-grid") or s.startswith("td3-")]:  # optuna-* have their own
        text = (sweeps_dir() / f"{stem}.toml").read_text()
        for preset in ("paper", "quick", "smoke"):
            plans = expand(parse_spec(text, stem, preset))
            assert [p.index for p in plans] == list(range(len(plans))) and len({p.key for p in plans}) == len(plans)
            if stem == "cartpole-grid":  # every point of the preset's grid, once (alpha = beta; uniform, seed 0)
                tenths = [round(0.1 * i, 1) for i in range(11)]
                alpha, threshold, sim_time, timing = {
                    "paper": (tenths, tenths, range(3, 11), ["reference"]),
                    "quick": ([0.5, 1.0], [0.25, 0.75], [3, 5], ["reference", "chip"]),
                    "smoke": ([0.5, 1.0], [0.5], [3], ["reference"]),
                }[preset]
                grid = itertools.product(alpha, threshold, sim_time, ["one-neuron", "two-neuron"], timing)
                assert len(plans) == {"paper": 1936, "quick": 32, "smoke": 4}[preset]
                assert {(p.alpha, p.threshold, p.sim_time, p.encoding, p.timing) for p in plans} == set(grid)
                assert all((p.variant, p.beta, p.sigma, p.seed) == ("snn", p.alpha, 0.0, 0) for p in plans)
            else:  # td3-<env>: 3 variants x the preset's seeds; the spiking ones at Table 2's membrane, T = 5
                seeds = {"paper": [0, 1, 2, 3, 4], "quick": [0, 1], "smoke": [0]}[preset]
                variants = ["ann", "snn-uniform", "snn-random"]
                assert len(plans) == 3 * len(seeds)
                assert sorted((p.variant, p.seed) for p in plans) == sorted(itertools.product(variants, seeds))
                table2 = {"td3-pendulum": (0.5, 0.5, 1.0), "td3-hopper": (0.5, 0.5, 2.0),  # the paper's Table 2
                          "td3-halfcheetah": (0.3, 0.3, 0.8), "td3-ant": (0.5, 0.5, 2.5)}[stem]
                for p in plans:
                    membrane = (p.alpha, p.beta, p.threshold, p.sim_time, p.encoding)
                    assert membrane == ((None,) * 5 if p.variant == "ann" else (*table2, 5, "two-neuron"))
                    assert p.sigma == {"ann": None, "snn-uniform": 0.0, "snn-random": 0.1}[p.variant]


def test_the_reproduction_presets_cover_the_paper_plane_with_the_stated_rules():
    text = (sweeps_dir() / "cartpole-grid.toml").read_text()
    specs = {name: parse_spec(text, "cartpole-grid", name) for name in ("reproduce", "reproduce-long", "reproduce-bootstrap")}
    plans = {name: expand(spec) for name, spec in specs.items()}
    point = lambda p: (p.alpha, p.threshold, p.sim_time, p.encoding)  # noqa: E731
    assert len(plans["reproduce"]) == len(plans["reproduce-long"]) == 484 and len(plans["reproduce-bootstrap"]) == 121
    assert {p.sim_time for p in plans["reproduce"]} == {3, 5} and {p.sim_time for p in plans["reproduce-long"]} == {7, 10}
    # the learning-rule slice is the T = 5 two-neuron plane of `reproduce`, point for point, with the other rule
    same_plane = {point(p) for p in plans["reproduce"] if (p.sim_time, p.encoding) == (5, "two-neuron")}
    assert {point(p) for p in plans["reproduce-bootstrap"]} == same_plane
    # the start-state slice is the T = 5 planes of `reproduce`, both encodings, with one start state per member
    fixed = parse_spec(text, "cartpole-grid", "reproduce-fixed-start")
    assert {point(p) for p in expand(fixed)} == {point(p) for p in plans["reproduce"] if p.sim_time == 5}
    assert fixed.agent["fixed_start"] is True and all(s.agent.get("fixed_start", False) is False for s in specs.values())
    for name, rule in (("reproduce", True), ("reproduce-long", True), ("reproduce-bootstrap", False)):
        assert specs[name].agent["truncation_as_terminal"] is rule, name
        assert specs[name].agent.get("episodes", 1000) == 1000 and specs[name].execution.emulator_episodes == 10
    assert fixed.agent["truncation_as_terminal"] is True and fixed.execution.emulator_episodes == 10
    td3 = parse_spec((sweeps_dir() / "td3-pendulum.toml").read_text(), "td3-pendulum", "reproduce")
    assert len(expand(td3)) == 15 and td3.agent["steps"] == 20_000 and td3.agent["eval_every"] == 1_000


def test_one_copy_of_the_specs_inside_the_package():
    assert (REPO / "sweeps").is_symlink()
    assert (REPO / "sweeps").resolve() == sweeps_dir().resolve() == (REPO / "snnsweep" / "sweeps").resolve()


@pytest.mark.parametrize("text,message", [
    (_bad('env_id = "CartPole-v0"', 'env_id = "Cartpole-v0"'), "unknown environment 'Cartpole-v0' (did you mean 'CartPole-v0'?)"),
    (_bad("alpha = [0.5]", "alpha = [0.5, 1.1]"), "grid.alpha = 1.1 is out of range (allowed: a number in [0, 1])"),
    (_bad("threshold = [0.5]", "threshold = [-0.1]"), "grid.threshold = -0.1 is out of range (allowed: a number in [0, 1e+30])"),
    (_bad("sim_time = [3]", "sim_time = [1]"), "grid.sim_time = 1 is out of range (allowed: an integer from 2 to"),
    (_bad("seed = [0]", "seed = []"), "grid.seed: empty axis"),
    (_bad("alpha = [0.5]", "alpha = { start = 0.5, stop = 0.1, step = 0.1 }"), "empty range"),
    (_bad("[grid]", "[grid"), "malformed TOML"),
    (_bad("threshold = [0.5]", "treshold = [0.5]"), "unknown key 'treshold' (did you mean 'threshold'?)"),
    (_bad("episodes = 5", "episodse = 5"), "unknown setting 'episodse' (did you mean 'episodes'?)"),
    (_bad("episodes = 5", 'episodes = "many"'), "agent.episodes: expected int"),
    (_bad("episodes = 5", "episodes = 0"), "agent.episodes = 0 is out of range (allowed: an integer from 1 to"),
    (_bad("sim_time = [3]", "sim_time = [3.5]"), "expected an integer"),
    (_bad('encoding = ["one-neuron"]', 'encoding = ["three-neuron"]'), "unknown encoding 'three-neuron'"),
    (_bad('name = "t"', 'name = "../etc"'), "invalid sweep name"),
    (_bad('name = "t"', 'name = "t\'; DROP TABLE snn_trials; --"'), "invalid sweep name"),
    (_bad('kind = "grid"', 'kind = "gird"'), "did you mean 'grid'"),
    (_bad("episodes = 5", "episodes = 5\nsim_time = 4"), "set it in [grid], not [agent]"),
    # NaN and inf in a range were a traceback (math.floor of nan), in a list accepted and stored as NULL
    (_bad("alpha = [0.5]", "alpha = { start = nan, stop = 1.0, step = 0.1 }"), "grid.alpha.start = nan is out of range (allowed: a finite number)"),
    (_bad("alpha = [0.5]", "alpha = { start = 0.0, stop = inf, step = 0.1 }"), "grid.alpha.stop = inf is out of range (allowed: a finite number)"),
    (_bad("alpha = [0.5]", "alpha = { start = 0.0, stop = 1.0, step = nan }"), "grid.alpha.step = nan is out of range (allowed: a finite number > 0)"),
    (_bad("alpha = [0.5]", "alpha = { start = 0.0, stop = 1e300, step = 1e-300 }"), "grid.alpha: the range has too many values"),
    (_bad("threshold = [0.5]", "threshold = [nan]"), "grid.threshold = nan is out of range (allowed: a number in [0, 1e+30])"),
    (_bad("threshold = [0.5]", "threshold = [inf]"), "grid.threshold = inf is out of range"),
    (_bad("[grid]", "[grid]\nsigma = [nan]"), "grid.sigma = nan is out of range (allowed: a number in [0, 10])"),
    (_bad("seed = [0]", "seed = [99999999999]"), "grid.seed = 99999999999 is out of range (allowed: an integer from 0 to 2,147,483,647)"),
    # agent settings: NaN, inf, negative and zero where the meaning needs > 0
    (_bad("episodes = 5", "episodes = 5\nlr = nan"), "agent.lr = nan is out of range (allowed: a number in (0, 1e+30])"),
    (_bad("episodes = 5", "episodes = 5\nlr = -0.001"), "agent.lr = -0.001 is out of range (allowed: a number in (0, 1e+30])"),
    (_bad("episodes = 5", "episodes = 5\nweight_scale = inf"), "agent.weight_scale = inf is out of range"),
    (_bad("episodes = 5", "episodes = 5\nweight_scale = 0"), "agent.weight_scale = 0 is out of range (allowed: a number in (0, 1000])"),
    (_bad("episodes = 5", "episodes = 5\ngamma = 1.5"), "agent.gamma = 1.5 is out of range (allowed: a number in [0, 1])"),
    (_bad("episodes = 5", "episodes = 5\neps_decay = -inf"), "agent.eps_decay = -inf is out of range"),
    (_bad("episodes = 5", "episodes = 5\nhidden = [64, -1]"), "agent.hidden = -1 is out of range (allowed: an integer from 1 to 65,536)"),
    (_bad("episodes = 5", "episodes = 99999999999"), "agent.episodes = 99999999999 is out of range (allowed: an integer from 1 to 10,000,000)"),
    # execution: max_trials has a ceiling (a 1e10 cap let a 2e9-point grid expand for minutes)
    (_bad("seed = [0]", "seed = [0]\n[execution]\nmax_trials = 10000000000"), "execution.max_trials = 10000000000 is out of range (allowed: an integer from 1 to 100,000)"),
    (_bad("seed = [0]", "seed = [0]\n[execution]\npopulation_size = 0"), "execution.population_size = 0 is out of range"),
    (_bad("[grid]", "[variants.snn]\nnetwork = \"snn\"\nsigma = nan\n[grid]"), "variants.snn.sigma = nan is out of range"),
])
def test_bad_specs_fail_with_a_clear_message(text, message):
    with pytest.raises(UserError) as err:
        parse_spec(text, "bad.toml")
    assert message in str(err.value)
    assert "\n" not in str(err.value)


def test_the_range_table_covers_every_number_of_the_agents_settings():
    """A numeric field added to DQNSettings or TD3Settings without an entry in snnsweep.params.AGENT fails here."""
    import dataclasses

    from snnsweep import params
    from snnsweep.sweep.algorithms import ALGORITHMS

    for name, algo in ALGORITHMS.items():
        numeric = {f.name for f in dataclasses.fields(algo.settings_type())
                   if isinstance(f.default, (int, float, tuple)) and not isinstance(f.default, bool)}
        assert numeric == set(params.AGENT[name]), (name, numeric ^ set(params.AGENT[name]))
        for key in numeric:  # every paper default lies inside its own range
            default = getattr(algo.default_settings(), key)
            for v in default if isinstance(default, tuple) else [default]:
                assert params.AGENT[name][key].admits(v), (name, key, v)


def test_a_long_value_is_cut_in_the_message():
    long_name = "x" * 10_000
    with pytest.raises(UserError) as err:
        parse_spec(_bad('name = "t"', f'name = "{long_name}"'), "bad.toml")
    assert len(str(err.value)) < 300 and "(10,002 characters)" in str(err.value)


def test_a_binary_spec_file_is_one_line(tmp_path):
    path = tmp_path / "binary.toml"
    path.write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff\xfe" * 10)
    with pytest.raises(UserError) as err:
        load_spec(path)
    assert str(err.value) == f"spec {path} is not UTF-8 text (byte 0: invalid start byte); a spec is a TOML file"


def test_a_huge_grid_is_refused_before_allocating():
    text = _bad("alpha = [0.5]", "alpha = { start = 0.0, stop = 1.0, step = 1e-12 }")
    t = time.perf_counter()
    with pytest.raises(UserError, match="more than max_trials"):
        parse_spec(text, "huge.toml")
    product = _bad("seed = [0]", "seed = { start = 0, stop = 999, step = 1 }").replace(
        "alpha = [0.5]", "alpha = { start = 0, stop = 0.999, step = 0.001 }")
    with pytest.raises(UserError, match="1,000,000 trials, more than execution.max_trials"):
        parse_spec(product, "product.toml")
    assert time.perf_counter() - t < 1.0


def test_unknown_preset_and_study():
    with pytest.raises(UserError, match="unknown preset 'quik'.*did you mean 'quick'"):
        load_spec(find_spec("cartpole", "grid"), "quik")
    with pytest.raises(UserError, match="unknown study 'cartpol'.*did you mean 'cartpole'"):
        find_spec("cartpol", "grid")


def test_cli_bad_spec_is_one_line_exit_2_and_writes_nothing(tmp_path):
    spec = tmp_path / "bad.toml"
    spec.write_text(_bad("alpha = [0.5]", "alpha = [2.0]"))
    db = tmp_path / "x.db"
    proc = run_cli("grid", str(spec), "--db", str(db), "--storage", str(tmp_path / "st"), timeout=120, cwd=tmp_path)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == ["error: bad.toml: grid.alpha = 2.0 is out of range (allowed: a number in [0, 1])"]
    assert not db.exists() and not (tmp_path / "st").exists()
