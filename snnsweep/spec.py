"""Sweep specifications: TOML files in `sweeps/`, loaded and validated into typed models.

A spec holds every number of a study; the code holds none of them twice. Layout of a file:

    [sweep]      name, kind ("grid" | "td3"), algorithm ("dqn" | "td3"), description, default_preset
    [agent]      overrides of the agent's settings dataclass (anything unnamed keeps the paper default)
    [grid]       the axes a trial varies over: variant, alpha, beta, threshold, sigma, sim_time,
                 encoding, timing, seed; each a list, a {start, stop, step} range, or (beta only)
                 the string "alpha" to tie beta to alpha as the paper does
    [variants.X] what a variant is: network ("snn" | "ann") and optionally sigma (randomised membranes)
    [execution]  population_size (cap per Ray task), max_trials, emulator_episodes
    [presets.X]  the same sections, deep-merged over the base (a leaf replaces, lists included)

Validation fails with one clear line (`UserError`) naming the file and key, before anything is
written: unknown keys (with a "did you mean"), wrong types, out-of-range values, empty axes, and a
grid too large to fit (its size is computed from the axis lengths, never by expanding it).
"""
from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from snnsweep import params
from snnsweep.agents.compiling import is_mode as is_compile_mode
from snnsweep.errors import UserError, did_you_mean, echo
from snnsweep.sweep.algorithms import get_algorithm

SPEC_KINDS = ("grid", "td3")
NETWORKS = ("snn", "ann")
AXES = ("variant", "alpha", "beta", "threshold", "sigma", "sim_time", "encoding", "timing", "seed")
# Settings fields that a trial's grid point decides; naming them in [agent] would say it twice.
GRID_OWNED_SETTINGS = ("sim_time", "encoding", "timing", "network")
DEFAULT_MAX_TRIALS = params.MAX_TRIALS  # refuse larger grids before allocating anything
NAME_CHARS = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789._-")

SECTIONS = ("sweep", "agent", "grid", "variants", "execution", "presets")
SWEEP_KEYS = ("name", "kind", "algorithm", "description", "default_preset")
EXECUTION_KEYS = ("population_size", "max_trials", "emulator_episodes", "compile")
DEFAULT_EMULATOR_EPISODES = 10  # a retention estimate for every model, at a few seconds per population
VARIANT_KEYS = ("network", "sigma")
RANGE_KEYS = ("start", "stop", "step")
# how trials are packed never changes a result: tuning these keeps the sweep (and its results)
HASH_FREE_EXECUTION = ("population_size", "max_trials", "compile")  # how it runs, not what it computes


# The helpers below (check_keys, expect_table, finite_number, check_agent, apply_preset, read_toml) are
# shared with the Optuna search specs (snnsweep.optuna.spec): one validation, one error style.


def check_keys(where: str, table: dict[str, Any], allowed: Any) -> None:
    """Every key of `table` is one of `allowed`; else one line with a "did you mean"."""
    for key in table:
        if key not in allowed:
            raise UserError(
                f"{where}: unknown key {echo(key)}{did_you_mean(key, allowed)}; expected one of {', '.join(allowed)}"
            )


def expect_table(where: str, value: Any) -> dict[str, Any]:
    """`value` if it is a TOML table (a dict)."""
    if not isinstance(value, dict):
        raise UserError(f"{where}: expected a table, got {type(value).__name__}")
    return value


def check_sweep_name(name: str) -> str:
    """Sweep names become file and folder names under storage/ and dashboards/: keep them plain."""
    if not isinstance(name, str) or not name or len(name) > 64 or not set(name) <= NAME_CHARS or name[0] in ".-":
        raise UserError(
            f"invalid sweep name {echo(name)}: use 1-64 letters, digits, '.', '_' or '-', not starting with '.' or '-'"
        )
    return name


@dataclass(frozen=True)
class Range:
    """An inclusive arithmetic range; values are rounded so that 0.1 steps give 0.3, not 0.30000000000000004."""

    start: float
    stop: float
    step: float

    def __len__(self) -> int:
        return int(math.floor((self.stop - self.start) / self.step + 1e-9)) + 1

    def values(self) -> list[float]:
        return [round(self.start + i * self.step, 10) for i in range(len(self))]


@dataclass(frozen=True)
class Variant:
    """A kind of trial: which network, and the per-neuron spread of its membrane parameters."""

    name: str
    network: str  # "snn" | "ann"
    sigma: float | None = None  # overrides the grid's sigma axis when set


@dataclass(frozen=True)
class Execution:
    population_size: int = 64  # members per population (one Ray task); caps memory per task
    max_trials: int = DEFAULT_MAX_TRIALS
    # every trained spiking member is scored on the emulator with this many episodes (0: not scored)
    emulator_episodes: int = DEFAULT_EMULATOR_EPISODES
    compile: bool | str = "auto"  # torch.compile training: true, false, or "auto" (snnsweep.agents.compiling)


@dataclass(frozen=True)
class SpecCommon:
    """What every validated spec carries (grids and TD3 comparisons here, Optuna searches in
    optuna/spec.py), with one preset applied; the sweep service's shared helpers need only this."""

    name: str
    algorithm: str
    description: str
    preset: str
    default_preset: str
    presets: tuple[str, ...]
    agent: dict[str, Any]
    execution: Execution
    source: str  # the TOML text as read
    path: str
    resolved: dict[str, Any] = field(repr=False)  # the merged document (preset applied), JSON-able


@dataclass(frozen=True)
class SweepSpec(SpecCommon):
    """A validated sweep specification (a grid or a TD3 comparison)."""

    kind: str
    axes: dict[str, tuple[Any, ...]]  # axis -> values (beta absent when tied)
    beta_tied: bool
    variants: dict[str, Variant]

    @property
    def spec_hash(self) -> str:
        """Identity of what the sweep computes: the resolved document, not its formatting, comments or packing."""
        ident = copy.deepcopy(self.resolved)
        for key in HASH_FREE_EXECUTION:
            ident.get("execution", {}).pop(key, None)
        doc = json.dumps(ident, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(doc.encode()).hexdigest()

    def n_trials_upper_bound(self) -> int:
        return math.prod(len(v) for v in self.axes.values())


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def finite_number(where: str, value: Any, *, integer: bool = False) -> float | int:
    """A finite number (an integer if asked) that the results database can store; its range is checked later."""
    return params.check(where, value, params.ANY_INTEGER if integer else params.FINITE)


def _axis(where: str, raw: Any, max_len: int) -> tuple[Any, ...]:
    if isinstance(raw, dict):
        check_keys(where, raw, RANGE_KEYS)
        missing = [k for k in RANGE_KEYS if k not in raw]
        if missing:
            raise UserError(f"{where}: a range needs start, stop and step (missing {', '.join(missing)})")
        start, stop = (finite_number(f"{where}.{k}", raw[k]) for k in ("start", "stop"))
        step = params.check(f"{where}.step", raw["step"], params.POSITIVE)
        if stop < start:
            raise UserError(f"{where}: empty range (stop {stop} < start {start})")
        rng = Range(start, stop, step)
        steps = (stop - start) / step  # may overflow to inf (stop = 1e300, step = 1e-300): count before len()
        if not steps < max_len:
            raise UserError(f"{where}: the range has {f'{steps + 1:,.0f}' if math.isfinite(steps) else 'too many'} "
                            f"values, more than max_trials = {max_len:,}")
        values: list[Any] = rng.values()
        if all(isinstance(raw[k], int) for k in RANGE_KEYS):
            values = [int(v) for v in values]
        return tuple(values)
    if isinstance(raw, list):
        if not raw:
            raise UserError(f"{where}: empty axis (the grid would have no trials)")
        if len(raw) > max_len:
            raise UserError(f"{where}: {len(raw)} values, more than max_trials = {max_len}")
        if len(set(map(repr, raw))) != len(raw):
            raise UserError(f"{where}: repeated values {echo(raw)}")
        return tuple(raw)
    raise UserError(f"{where}: expected a list of values or a {{start, stop, step}} range, got {echo(raw)}")


def _check_axis_values(where: str, axis: str, values: tuple[Any, ...], variants: dict[str, Variant]) -> None:
    for v in values:
        if axis in params.PARAMETERS:  # the parameter table: range or choices
            params.PARAMETERS[axis].check(where, v)
        elif axis == "variant":
            if v not in variants:
                raise UserError(f"{where}: unknown variant {echo(v)}{did_you_mean(str(v), variants)}; define it in [variants.{echo(v, 40)}]")


def check_agent(where: str, algorithm: str, agent: dict[str, Any]) -> None:
    """An [agent] section: known settings of `algorithm`, of the default's type, in params.AGENT's ranges,
    then the settings dataclass's own checks (all without torch: snnsweep.agents.settings)."""
    fields = get_algorithm(algorithm).settings_fields()
    settable = [n for n in fields if n not in GRID_OWNED_SETTINGS]
    for key, value in agent.items():
        if key in GRID_OWNED_SETTINGS:
            raise UserError(f"{where}: {echo(key)} is decided per trial; set it in [grid], not [agent]")
        if key == "compile":
            raise UserError(f"{where}: 'compile' is how a sweep runs, not what it trains; set it in [execution]")
        if key not in fields:
            raise UserError(f"{where}: unknown setting {echo(key)}{did_you_mean(key, settable)} for {algorithm}")
        f = fields[key]
        default = f.default if f.default is not dataclasses.MISSING else None
        if default is not None and not _same_type(default, value):
            raise UserError(
                f"{where}.{key}: expected {type(default).__name__} (like the default {default!r}), got {echo(value)}"
            )
        _check_setting_range(f"{where}.{key}", algorithm, key, value)
    algo = get_algorithm(algorithm)
    env_id = agent.get(algo.env_field, getattr(algo.default_settings(), algo.env_field, None))
    if env_id is not None:
        _check_env(f"{where}.{algo.env_field}", env_id)
    try:  # the agent's own checks (budgets >= 1, known env for this agent, ...)
        settings = algo.make_settings(agent)
        if hasattr(settings, "validate"):
            settings.validate()
    except (ValueError, TypeError, UserError) as exc:
        raise UserError(f"{where}: {exc}") from None


def _check_setting_range(where: str, algorithm: str, key: str, value: Any) -> None:
    """An agent setting's number(s) against params.AGENT (floats without an entry: finite; layer widths: each)."""
    for v in value if isinstance(value, (list, tuple)) else [value]:
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            bound = params.AGENT[algorithm].get(key, params.ANY_INTEGER if isinstance(v, int) else params.FINITE)
            params.check(where, v, bound)


def _same_type(default: Any, value: Any) -> bool:
    if isinstance(default, bool) or isinstance(value, bool):
        return isinstance(default, bool) and isinstance(value, bool)
    if isinstance(default, float):
        return isinstance(value, (int, float))
    if isinstance(default, (tuple, list)):
        return isinstance(value, (tuple, list))
    return isinstance(value, type(default))


def _check_env(where: str, env_id: Any) -> None:
    import gymnasium  # on first use: a spec without an environment setting, and `snnsweep --help`, never load it

    if not isinstance(env_id, str) or env_id not in gymnasium.envs.registry:
        ids = [k for k in gymnasium.envs.registry if "/" not in k]
        raise UserError(f"{where}: unknown environment {echo(env_id)}{did_you_mean(str(env_id), ids)}")


def read_toml(where: str, text: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{where}: malformed TOML: {exc}") from None


def apply_preset(
    where: str, doc: dict[str, Any], preset: str | None, sections: tuple[str, ...] = SECTIONS
) -> tuple[dict[str, Any], str | None, str, tuple[str, ...]]:
    """(document with the preset merged in and [presets] removed, chosen preset, default preset, all presets)."""
    check_keys(where, doc, sections)
    presets = expect_table(f"{where}: [presets]", doc.get("presets", {}))
    head = expect_table(f"{where}: [sweep]", doc.get("sweep", {}))
    default_preset = head.get("default_preset") or (next(iter(presets)) if presets else "")
    chosen = preset or default_preset or None
    body = {k: v for k, v in doc.items() if k != "presets"}
    if chosen is not None:
        if chosen not in presets:
            raise UserError(
                f"{where}: unknown preset {echo(chosen)}{did_you_mean(chosen, presets)}; expected one of {', '.join(presets) or '(none)'}"
            )
        over = expect_table(f"{where}: [presets.{chosen}]", presets[chosen])
        check_keys(f"{where}: [presets.{chosen}]", over, [s for s in sections if s not in ("presets", "sweep")])
        body = _merge(body, over)
    return body, chosen, default_preset, tuple(presets)


def parse_spec(text: str, path: str = "<spec>", preset: str | None = None) -> SweepSpec:
    """Validate TOML text into a SweepSpec with `preset` applied (the file's default_preset if None)."""
    where = Path(path).name
    doc, chosen, default_preset, presets = apply_preset(where, read_toml(where, text), preset)

    head = expect_table(f"{where}: [sweep]", doc.get("sweep", {}))
    check_keys(f"{where}: [sweep]", head, SWEEP_KEYS)
    for key in ("name", "kind", "algorithm"):
        if key not in head:
            raise UserError(f"{where}: [sweep] needs {key!r}")
    name = check_sweep_name(head["name"])
    kind, algorithm = head["kind"], head["algorithm"]
    if kind not in SPEC_KINDS:
        raise UserError(f"{where}: sweep.kind {echo(kind)}{did_you_mean(str(kind), SPEC_KINDS)} is not one of {', '.join(SPEC_KINDS)}")

    ex_raw = expect_table(f"{where}: [execution]", doc.get("execution", {}))
    check_keys(f"{where}: [execution]", ex_raw, EXECUTION_KEYS)
    if "compile" in ex_raw and not is_compile_mode(ex_raw["compile"]):
        raise UserError(f"{where}: execution.compile = {echo(ex_raw['compile'])}: expected true, false or \"auto\"")
    for key, value in ex_raw.items():
        if key != "compile":
            params.check(f"{where}: execution.{key}", value, params.EXECUTION[key])
    execution = Execution(**ex_raw)

    variants_raw = expect_table(f"{where}: [variants]", doc.get("variants", {"snn": {"network": "snn"}}))
    variants: dict[str, Variant] = {}
    for vname, vraw in variants_raw.items():
        vw = f"{where}: variants.{vname}"
        check_keys(vw, expect_table(vw, vraw), VARIANT_KEYS)
        network = vraw.get("network")
        if network not in NETWORKS:
            raise UserError(f"{vw}.network: {echo(network)} is not one of {', '.join(NETWORKS)}")
        sigma = vraw.get("sigma")
        if sigma is not None:
            params.PARAMETERS["sigma"].check(f"{vw}.sigma", sigma)
        variants[vname] = Variant(vname, network, sigma)

    grid_raw = expect_table(f"{where}: [grid]", doc.get("grid", {}))
    check_keys(f"{where}: [grid]", grid_raw, AXES)
    grid_raw = {"variant": list(variants)[:1], **grid_raw}
    beta_tied = grid_raw.get("beta") == "alpha"
    axes: dict[str, tuple[Any, ...]] = {}
    for axis in AXES:
        if axis not in grid_raw or (axis == "beta" and beta_tied):
            continue
        aw = f"{where}: grid.{axis}"
        axes[axis] = _axis(aw, grid_raw[axis], execution.max_trials)
        _check_axis_values(aw, axis, axes[axis], variants)
    if beta_tied and "alpha" not in axes:
        raise UserError(f"{where}: grid.beta = \"alpha\" needs a grid.alpha axis")
    size = math.prod(len(v) for v in axes.values())
    if size > execution.max_trials:
        raise UserError(
            f"{where}: the grid has {size:,} trials, more than execution.max_trials = {execution.max_trials:,}; "
            "shrink an axis or raise max_trials"
        )
    if any(variants[v].network == "snn" for v in axes["variant"]):
        for axis in ("alpha", "threshold", "sim_time", "encoding"):
            if axis not in axes:
                raise UserError(f"{where}: grid.{axis} is needed for spiking variants")

    agent = expect_table(f"{where}: [agent]", doc.get("agent", {}))
    check_agent(f"{where}: agent", algorithm, agent)
    resolved = {**doc, "sweep": {k: v for k, v in head.items() if k not in ("description", "default_preset")}}
    return SweepSpec(
        name=name, kind=kind, algorithm=algorithm, description=head.get("description", ""),
        preset=chosen or "", default_preset=default_preset, presets=presets, agent=dict(agent), axes=axes, beta_tied=beta_tied,
        variants=variants, execution=execution, source=text, path=str(path), resolved=resolved,
    )


def sweeps_dir() -> Path:
    """The shipped specs (the package's own `sweeps/` folder; the repository's top-level `sweeps/` links to it)."""
    return Path(str(resources.files("snnsweep") / "sweeps"))


def available_specs() -> list[str]:
    return sorted(p.stem for p in sweeps_dir().glob("*.toml"))


def find_spec(study: str, kind: str) -> Path:
    """`cartpole` -> sweeps/cartpole-grid.toml (kind grid), `hopper` -> sweeps/td3-hopper.toml; a path is used as is."""
    as_path = Path(study)
    if study.endswith(".toml"):
        if not as_path.is_file():
            raise UserError(f"spec file {study} does not exist")
        return as_path
    stem = {"grid": f"{study}-grid", "td3": f"td3-{study}"}[kind]
    candidate = sweeps_dir() / f"{stem}.toml"
    if not candidate.is_file():
        known = [s for s in available_specs() if (s.endswith("-grid") if kind == "grid" else s.startswith("td3-"))]
        studies = [s.removesuffix("-grid") if kind == "grid" else s.removeprefix("td3-") for s in known]
        raise UserError(f"unknown study {echo(study)}{did_you_mean(study, studies)}; available: {', '.join(studies)}")
    return candidate


def read_spec_file(path: Path) -> str:
    """A spec file's text; unreadable or not UTF-8 (TOML is UTF-8) is one line."""
    try:
        return path.read_text(encoding="utf-8")
    except OSError as exc:
        raise UserError(f"cannot read spec {path}: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise UserError(f"spec {path} is not UTF-8 text (byte {exc.start:,}: {exc.reason}); a spec is a TOML file") from None


def load_spec(path: str | Path, preset: str | None = None) -> SweepSpec:
    path = Path(path)
    return parse_spec(read_spec_file(path), str(path), preset)
