"""The parameter table (snnsweep.params): one row per swept parameter, read by every check; spec validation without torch."""
import math
import os
import subprocess
import sys

import pytest

from snnsweep import params
from snnsweep.errors import UserError
from snnsweep.params import PARAMETERS
from support.paths import REPO

SAMPLES = (-1, -0.5, 0, 0.0, 0.1, 0.5, 1, 1.0, 1.5, 2, 3, 7, 10**12, math.nan, math.inf, -math.inf)


def test_every_row_says_name_type_range_unit_and_meaning():
    for name, p in PARAMETERS.items():
        assert p.name == name and p.type in (int, float, str) and p.meaning, name
        if p.type is str:
            assert p.bound is None and len(p.choices) >= 2 and p.range == "one of " + ", ".join(p.choices)
        else:
            assert p.bound is not None and not p.choices and p.bound.integer == (p.type is int), name
    assert (params.ENCODINGS, params.TIMINGS) == (PARAMETERS["encoding"].choices, PARAMETERS["timing"].choices)


def test_the_grid_axes_and_the_search_dimensions_are_rows_of_the_table():
    from snnsweep.optuna.spec import PARAMETERS as SEARCHED
    from snnsweep.spec import AXES

    assert set(AXES) - {"variant"} == set(PARAMETERS)  # a spec defines its variants itself
    assert set(SEARCHED) <= set(PARAMETERS)
    for algorithm in params.AGENT.values():  # the agents' sim_time is the table's
        assert algorithm["sim_time"] is PARAMETERS["sim_time"].bound


@pytest.mark.parametrize("name", [n for n, p in PARAMETERS.items() if p.bound is not None])
def test_a_spec_refuses_exactly_what_the_code_refuses(name):
    """The spec check (`key = v is out of range`) and the code's own (`name must ...`) read one range."""
    p = PARAMETERS[name]
    for v in SAMPLES:
        if p.type is int and isinstance(v, float):
            continue  # a spec refuses a float for an integer before its range (`expected an integer`)
        try:
            p.check("x.toml: grid." + name, v)
            spec_ok = True
        except UserError as exc:
            spec_ok = False
            assert str(exc) == f"x.toml: grid.{name} = {v!r} is out of range (allowed: {p.range})"
        code_ok = p.violation(v) is None
        if p.type is int and v > params.INT_MAX == p.bound.high:  # the database's cap, not the meaning's: refused only where stored
            assert not spec_ok and code_ok
        else:
            assert spec_ok == code_ok, (name, v)


def test_the_code_checks_read_the_table_and_keep_their_wording():
    from snnsweep.agents.settings import DQNSettings, TD3Settings
    from snnsweep.snn import Membrane, SpikingNetwork

    with pytest.raises(ValueError, match=r"^beta must lie in \[0, 1\], got 1.2$"):
        Membrane(0.5, 1.2, 0.2)
    with pytest.raises(ValueError, match=r"^threshold must lie in \[0, 1e\+30\], got -1.0$"):
        Membrane(0.5, 0.5, -1.0)
    with pytest.raises(ValueError, match=r"^sigma must lie in \[0, 10\], got nan$"):
        Membrane(0.5, 0.5, 0.2, math.nan)
    with pytest.raises(ValueError, match=r"^simulation time must lie in \[2, 100\] \(T steps give T-1 updates\), got 1$"):
        SpikingNetwork([2, 4, 1], [Membrane(0.5, 0.5, 0.2)], [0], sim_time=1)
    with pytest.raises(ValueError, match=r"^sim_time must lie in \[2, 100\] \(T steps give T-1 updates\), got 1$"):
        DQNSettings(sim_time=1).validate()
    with pytest.raises(ValueError, match=r"^gamma must lie in \[0, 1\], got 1.5$"):
        DQNSettings(gamma=1.5).validate()
    with pytest.raises(ValueError, match=r"^hidden layer widths must lie in \[1, 65,536\] \(one or more layers\), got \(64, 0\)$"):
        DQNSettings(hidden=(64, 0)).validate()
    with pytest.raises(UserError, match=r"^sim-time must lie in \[2, 100\] \(T steps give T-1 updates\), got 1$"):
        TD3Settings(sim_time=1)
    with pytest.raises(UserError, match=r"^replay-size must lie in \[1, 100,000,000\], got 0$"):
        TD3Settings(replay_size=0)
    assert TD3Settings(steps=params.MAX_STEPS).steps == params.MAX_STEPS  # the meaning's bound, not the database's
    with pytest.raises(UserError, match=r"^steps must lie in \[1, 1,000,000,000\], got 1000000000001$"):
        TD3Settings(steps=10**12 + 1)


def test_spec_validation_does_not_import_torch():
    """Every bundled spec (snnsweep/sweeps/*.toml), every preset, parsed and validated in a fresh interpreter
    that never loads torch: the parameter table, the settings dataclasses and the env ids are torch-free."""
    code = """if True:
        import sys
        from snnsweep.spec import available_specs, load_spec, read_spec_file, read_toml, sweeps_dir
        from snnsweep.optuna.spec import load_optuna_spec

        checked = 0
        for stem in available_specs():
            path = sweeps_dir() / f"{stem}.toml"
            load = load_optuna_spec if stem.startswith("optuna-") else load_spec
            for preset in read_toml(path.name, read_spec_file(path)).get("presets") or [None]:
                load(path, preset)
                checked += 1
        loaded = sorted(m for m in sys.modules if m == "torch" or m.startswith("torch."))
        assert "torch" not in sys.modules, loaded[:5]
        print(checked)
    """
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 0, proc.stderr
    from snnsweep.spec import available_specs, read_spec_file, read_toml, sweeps_dir

    presets = 0
    for stem in available_specs():
        path = sweeps_dir() / f"{stem}.toml"
        presets += len(read_toml(path.name, read_spec_file(path)).get("presets") or [None])
    assert int(proc.stdout) == presets >= len(available_specs()) == 9


def test_the_optuna_spec_parser_uses_only_public_helpers_of_the_grid_spec_parser():
    import ast
    import inspect

    from snnsweep.optuna import spec as optuna_spec

    tree = ast.parse(inspect.getsource(optuna_spec))
    imported = [a.name for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.module == "snnsweep.spec"
                for a in node.names]
    assert imported and not [n for n in imported if n.startswith("_")]


def test_the_command_line_describes_the_swept_parameters_from_the_table():
    import inspect

    from snnsweep import cli

    commands = {"train cartpole": cli.train_cartpole, "train hopper": cli._train_td3_command("hopper")}
    for command, function in commands.items():
        options = inspect.signature(function).parameters
        for name in set(options) & set(PARAMETERS):
            text = options[name].default.help  # 'Firing threshold (...), in [0, 1e+30] (published notebook: 0.2).'
            assert text.startswith(params.option_help(name).rstrip(".")), (command, name, text)
    assert params.option_help("sim_time", "paper: 5") == "Simulation steps per inference, in [2, 100]; T steps give T-1 updates (paper: 5)."


def test_the_architecture_doc_shows_the_table_as_it_is():

    def cell(p):
        allowed = p.bound.condition(stored=False) if p.bound is not None else " \\| ".join(p.choices)
        return (f"| `{p.name}` | {p.type.__name__} | {allowed} | {p.unit or '-'} | "
                f"{p.meaning}{f'; {p.why}' if p.why else ''} |")

    doc = (REPO / "docs" / "ARCHITECTURE.md").read_text()
    rows = "\n".join(["| name | type | range | unit | meaning |", "|---|---|---|---|---|",
                      *(cell(p) for p in PARAMETERS.values())])
    assert rows in doc
