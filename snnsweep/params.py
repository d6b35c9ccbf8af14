"""The parameter table: every swept parameter (name, type, range, unit, meaning), and the allowed range
of every other number a user can give (spec values, agent settings, command-line options).

`PARAMETERS` is what a trial varies over (a grid's axes, an Optuna search's dimensions); the spec
parsers, the command line, `snnsweep.snn.Membrane`, `SpikingNetwork` and the agents' settings all
read it, so each range is written here once. This module imports nothing heavy (no torch): spec
validation runs without it.

Two checks read the ranges. `check` is for values a user wrote (a spec key, an option): a value of
the wrong type, NaN or infinite, or outside its range is refused with one line naming the key and
the allowed range. Integers there are bounded by INT_MAX even where the meaning has no upper
limit: they are stored in the results database, whose Integer columns are 32-bit on PostgreSQL.
`require` is for the code's own objects (a membrane, a settings dataclass): `NAME must be >= 0,
got -1`, without the database's cap.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from snnsweep.errors import UserError, did_you_mean, echo

INT_MAX = 2**31 - 1  # the largest value an Integer column holds on every backend
MAX_TRIALS = 100_000  # a grid this size takes seconds to expand and record; more is refused before expanding
MAX_PARALLEL = 65_536  # workers / concurrency: more than any cluster has CPUs
# Upper bounds of what a trial trains with: memory grows with each (activations kept for backpropagation
# through time with sim_time and the batch; replay with its size; evaluation envs with eval_parallel), so
# a value far beyond any useful one is refused before anything trains instead of ending in a MemoryError
MAX_SIM_TIME = 100  # ten times the paper's largest T (10)
MAX_BATCH = 65_536
MAX_REPLAY = 100_000_000  # transitions per member (the paper: 1e6)
MAX_EPISODES = 10_000_000
MAX_STEPS = 1_000_000_000
MAX_EVAL_EPISODES = 100_000


@dataclass(frozen=True)
class Bound:
    """A closed range [low, high] (None: unbounded), optionally excluding low; integers or finite floats."""

    low: float | None = None
    high: float | None = None
    integer: bool = False
    low_open: bool = False  # low itself is not allowed (a learning rate must be > 0)

    def _high(self, stored: bool) -> float | None:
        # INT_MAX on an integer is the results database's cap, not part of the meaning
        return None if not stored and self.integer and self.high == INT_MAX else self.high

    def admits(self, v: float, *, stored: bool = True) -> bool:
        """Whether `v` lies in the range; stored=False: a value that never reaches the results database
        (a run folder's settings), so INT_MAX does not bound it."""
        if not math.isfinite(v):
            return False
        if self.low is not None and (v <= self.low if self.low_open else v < self.low):
            return False
        high = self._high(stored)
        return high is None or v <= high

    def describe(self) -> str:
        """The range as a noun phrase, for 'allowed: ...': 'a number in [0, 1]', 'an integer from 1 to 100,000'."""
        if self.integer:
            return f"an integer from {self.low:,} to {INT_MAX if self.high is None else self.high:,}"
        condition = self.condition()
        return f"a number {condition}" if condition.startswith("in ") else f"a finite number {condition}".rstrip()

    def condition(self, *, stored: bool = True) -> str:
        """The range as a short condition: 'in [0, 1]', '>= 2', '> 0', '' (any finite number); stored=False: without INT_MAX."""
        high = self._high(stored)
        num = (lambda x: f"{x:,}") if self.integer else (lambda x: f"{x:g}")
        if self.low is not None and high is not None:
            return f"in {'(' if self.low_open else '['}{num(self.low)}, {num(high)}]"
        if self.low is not None:
            return f"{'>' if self.low_open else '>='} {num(self.low)}"
        return f"<= {num(high)}" if high is not None else ""

    def requirement(self, *, stored: bool = True) -> str:
        """The condition as a verb phrase, for 'NAME must ...': 'lie in [0, 1]', 'be >= 2', 'be > 0'."""
        condition = self.condition(stored=stored)
        if not condition:
            return "be a finite number"
        return ("lie " if condition.startswith("in ") else "be ") + condition


def _int(low: int, high: int | None = None) -> Bound:
    return Bound(low, INT_MAX if high is None else high, integer=True)


FINITE = Bound()  # any finite number (the range is checked where the meaning is known)
ANY_INTEGER = Bound(-INT_MAX - 1, INT_MAX, integer=True)
UNIT = Bound(0.0, 1.0)  # decays, discount factors, probabilities
NON_NEGATIVE = Bound(0.0)
POSITIVE = Bound(0.0, low_open=True)
COUNT = _int(1)  # budgets, sizes, periods
COUNT0 = _int(0)  # the same where 0 means "none"
SEED = _int(0)


@dataclass(frozen=True)
class Param:
    """One swept parameter: its name, type (float, int or str), range (a Bound, or the choices of a str),
    unit and meaning; `why` says why the range is what it is and is quoted where a value is refused."""

    name: str
    type: type
    bound: Bound | None = None  # numbers
    choices: tuple[str, ...] = ()  # strings
    unit: str = ""
    meaning: str = ""
    why: str = ""

    @property
    def range(self) -> str:
        """The allowed values in words, as error messages and `--help` show them."""
        return self.bound.describe() if self.bound is not None else "one of " + ", ".join(self.choices)

    def check(self, where: str, value: Any) -> Any:
        """A value a user wrote (a spec's `where`) against this row; one UserError line if it is not allowed."""
        if self.bound is not None:
            return check(where, value, self.bound)
        if value not in self.choices:
            raise UserError(f"{where}: unknown {self.name} {echo(value)}{did_you_mean(str(value), self.choices)}; "
                            f"expected one of {', '.join(self.choices)}")
        return value

    def violation(self, value: Any, label: str | None = None) -> str | None:
        """The code's own check (a membrane, a network, a settings field): None, or `label must ..., got value`."""
        if self.bound is not None:
            return violation(label or self.name, value, self.bound, self.why)
        if value not in self.choices:
            return f"{label or self.name} must be one of {', '.join(self.choices)}, got {value!r}"
        return None

    def require(self, value: Any, label: str | None = None, error: type[Exception] = ValueError) -> None:
        """`violation`, raised as `error`."""
        problem = self.violation(value, label)
        if problem:
            raise error(problem)


# What a trial varies over: a grid's axes (plus `variant`, which a spec defines) and an Optuna search's
# parameters. A Membrane holds alpha, beta, threshold and sigma; an agent's settings sim_time,
# encoding and timing; the member its seed.
PARAMETERS = {p.name: p for p in (
    Param("alpha", float, UNIT, unit="fraction kept per update", meaning="synaptic current decay"),
    Param("beta", float, UNIT, unit="fraction kept per update", meaning="membrane voltage decay"),
    Param("threshold", float, Bound(0.0, 1e30), unit="membrane voltage",  # any finite threshold runs (one that never fires too)
          meaning="firing threshold (a hidden neuron spikes above it, then resets to 0)"),
    Param("sigma", float, Bound(0.0, 10.0), unit="fraction of the mean",
          meaning="relative std of the per-neuron draws of alpha, beta and threshold (0: uniform membranes)"),
    Param("sim_time", int, _int(2, MAX_SIM_TIME), unit="simulation steps",
          meaning="simulation steps per inference", why="T steps give T-1 updates"),
    Param("encoding", str, choices=("one-neuron", "two-neuron"),
          meaning="observation encoding (two-neuron: the signs split over two input neurons)"),
    Param("timing", str, choices=("reference", "chip"),
          meaning="spike timing (reference: the published arithmetic; chip: one update of synaptic delay per layer)"),
    Param("seed", int, SEED, meaning="a member's seed (weights, environment, replay, exploration)"),
)}
ENCODINGS = PARAMETERS["encoding"].choices
TIMINGS = PARAMETERS["timing"].choices

# a grid spec's [execution] section
EXECUTION = {"population_size": COUNT, "max_trials": _int(1, MAX_TRIALS), "emulator_episodes": _int(0, 100_000)}
# an Optuna spec's [optuna] and [pruning] sections (concurrency 0: one trial per CPU of the cluster)
OPTUNA = {"trials": _int(1, MAX_TRIALS), "seeds": SEED, "sampler_seed": SEED, "startup_trials": _int(0, MAX_TRIALS),
          "concurrency": _int(0, MAX_PARALLEL), "grace_evals": COUNT, "reduction_factor": _int(2, 1000)}
# the agents' settings dataclasses (snnsweep.agents.settings: DQNSettings, TD3Settings), as an [agent] section may
# set them and as their own validation checks them; `hidden` is checked per layer width; a test ties these to
# the dataclasses' fields
_SIM_TIME = PARAMETERS["sim_time"].bound
_WEIGHT_SCALE = Bound(0.0, 1000.0, low_open=True)
_LR = Bound(0.0, 1e30, low_open=True)  # any positive rate trains; one that diverges fails with its reason
_NOISE = Bound(0.0, 100.0)  # in units of the action range
AGENT = {
    "dqn": {"episodes": _int(1, MAX_EPISODES), "hidden": _int(1, 65_536), "sim_time": _SIM_TIME,
            "weight_scale": _WEIGHT_SCALE, "batch_size": _int(1, MAX_BATCH), "gamma": UNIT, "eps_start": UNIT,
            "eps_end": UNIT, "eps_decay": UNIT, "learn_every": COUNT, "target_every": COUNT, "lr": _LR,
            "replay_size": _int(1, MAX_REPLAY), "member_chunk": COUNT0},  # 0: the whole population in one update call
    "td3": {"steps": _int(1, MAX_STEPS), "warmup_steps": _int(0, MAX_STEPS), "batch_size": _int(1, MAX_BATCH),
            "gamma": UNIT, "tau": UNIT, "policy_delay": COUNT, "policy_noise": _NOISE, "noise_clip": _NOISE,
            "exploration_noise": _NOISE, "actor_lr": _LR, "critic_lr": _LR, "hidden": _int(1, 65_536),
            "replay_size": _int(1, MAX_REPLAY), "eval_every": COUNT0, "eval_episodes": _int(1, MAX_EVAL_EPISODES),
            "final_eval_episodes": _int(1, MAX_EVAL_EPISODES), "eval_seed": SEED, "eval_parallel": _int(1, MAX_PARALLEL),
            "sim_time": _SIM_TIME, "weight_scale": _WEIGHT_SCALE,
            "memory_fraction": Bound(0.0, 1.0, low_open=True), "progress_every": COUNT,
            "snapshot_every": _int(0, MAX_STEPS)},
}
# command-line options (and arguments) that take a number
OPTIONS = {"--workers": _int(1, MAX_PARALLEL), "--concurrency": _int(1, MAX_PARALLEL), "--trials": OPTUNA["trials"],
           "--top": _int(1, 1_000_000), "--limit": _int(1, 10_000_000), "trial id": _int(1),
           "--episodes": _int(1, 100_000), "--seed": SEED, "--port": _int(0, 65_535),
           "--population-size": EXECUTION["population_size"], "--timeout": Bound(0.0, 1e9)}  # --timeout 0: no limit


def check(where: str, value: Any, bound: Bound) -> int | float:
    """`value` if it is a number (an integer where `bound` says so) within `bound`; else one UserError line.

    `where` names the key as the user wrote it (`cartpole.toml: agent.lr`, `--workers`).
    """
    sep = " " if where.startswith("-") else " = "
    if isinstance(value, bool) or not isinstance(value, int if bound.integer else (int, float)):
        kind = "an integer" if bound.integer else "a number"
        raise UserError(f"{where}: expected {kind}, got {echo(value)}")
    if not bound.admits(value):
        raise UserError(f"{where}{sep}{echo(value)} is out of range (allowed: {bound.describe()})")
    return value


def violation(label: str, value: Any, bound: Bound, why: str = "") -> str | None:
    """None if `bound` admits `value`, else `label must be >= 2 (why), got 1`: the check of the code's own
    objects (INT_MAX aside: these values are not stored in the results database as they are)."""
    if bound.admits(value, stored=False):
        return None
    return f"{label} must {bound.requirement(stored=False)}{f' ({why})' if why else ''}, got {value}"


def require(label: str, value: Any, bound: Bound, why: str = "", error: type[Exception] = ValueError) -> None:
    """`violation`, raised as `error`."""
    problem = violation(label, value, bound, why)
    if problem:
        raise error(problem)


def check_settings(algorithm: str, settings: Any, error: type[Exception] = ValueError, dashes: bool = False) -> None:
    """Every number of an agent's settings dataclass against AGENT[algorithm], in the table's order.

    Messages name the field (`batch_size must be >= 1, got 0`; with `dashes`, as the command line spells
    it: `batch-size`); a tuple (the hidden layer widths) needs one or more entries, each in range.
    """
    for name, bound in AGENT[algorithm].items():
        value = getattr(settings, name)
        label = name.replace("_", "-") if dashes else name
        why = PARAMETERS[name].why if name in PARAMETERS else ""
        if isinstance(value, (tuple, list)):
            if not value or not all(bound.admits(v, stored=False) for v in value):
                raise error(f"{label} layer widths must {bound.requirement(stored=False)} (one or more layers), "
                            f"got {tuple(value)}")
        else:
            require(label, value, bound, why, error)


def check_option(name: str, value: int | float | None) -> None:
    """A command-line option's value (None: not given) against OPTIONS."""
    if value is not None:
        check(name, value, OPTIONS[name])


def option_help(name: str, note: str = "") -> str:
    """`--help` of a command-line option that sets a swept parameter, from PARAMETERS: its meaning and
    range, then `note` (where the default comes from): 'Firing threshold (...), >= 0 (published notebook: 0.2).'"""
    p = PARAMETERS[name]
    allowed = p.bound.condition(stored=False) if p.bound is not None else " | ".join(p.choices)
    return f"{p.meaning[0].upper()}{p.meaning[1:]}, {allowed}{f'; {p.why}' if p.why else ''}{f' ({note})' if note else ''}."
