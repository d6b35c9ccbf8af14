"""The allowed range of every number a user can give: spec values, agent settings, command-line options.

One table per place a number comes from, and one check (`check`) that every reader calls: a value
of the wrong type, NaN or infinite, or outside its range is refused with one line naming the key
and the allowed range. Integers are bounded by INT_MAX even where the meaning has no upper limit:
they are stored in the results database, whose Integer columns are 32-bit on PostgreSQL.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from snnsweep.errors import UserError, echo

INT_MAX = 2**31 - 1  # the largest value an Integer column holds on every backend
MIN_SIM_TIME = 2  # T steps give T-1 updates: below 2 the network never updates
MAX_TRIALS = 100_000  # a grid this size takes seconds to expand and record; more is refused before expanding
MAX_PARALLEL = 65_536  # workers / concurrency: more than any cluster has CPUs


@dataclass(frozen=True)
class Bound:
    """A closed range [low, high] (None: unbounded), optionally excluding low; integers or finite floats."""

    low: float | None = None
    high: float | None = None
    integer: bool = False
    low_open: bool = False  # low itself is not allowed (a learning rate must be > 0)

    def admits(self, v: float) -> bool:
        if not math.isfinite(v):
            return False
        if self.low is not None and (v <= self.low if self.low_open else v < self.low):
            return False
        return self.high is None or v <= self.high

    def describe(self) -> str:
        high = INT_MAX if self.integer and self.high is None else self.high
        if self.integer:
            return f"an integer from {self.low:,} to {high:,}"
        if self.low is not None and high is not None:
            return f"a number in {'(' if self.low_open else '['}{self.low:g}, {high:g}]"
        if self.low is not None:
            return f"a finite number {'>' if self.low_open else '>='} {self.low:g}"
        return "a finite number" + (f" <= {high:g}" if high is not None else "")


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

# what a trial varies over: a grid's axes and an Optuna search's parameters
MEMBRANE = {"alpha": UNIT, "beta": UNIT, "threshold": NON_NEGATIVE, "sigma": NON_NEGATIVE,
            "sim_time": _int(MIN_SIM_TIME), "seed": SEED}
# a grid spec's [execution] section
EXECUTION = {"population_size": COUNT, "max_trials": _int(1, MAX_TRIALS), "emulator_episodes": _int(0, 100_000)}
# an Optuna spec's [optuna] and [pruning] sections (concurrency 0: one trial per CPU of the cluster)
OPTUNA = {"trials": _int(1, MAX_TRIALS), "seeds": SEED, "sampler_seed": SEED, "startup_trials": _int(0, MAX_TRIALS),
          "concurrency": _int(0, MAX_PARALLEL), "grace_evals": COUNT, "reduction_factor": _int(2, 1000)}
# the agents' settings dataclasses (snnsweep.agents.dqn.DQNSettings, snnsweep.agents.td3.TD3Settings), as an
# [agent] section may set them; `hidden` is checked per layer width; a test ties these to the dataclasses' fields
AGENT = {
    "dqn": {"episodes": COUNT, "hidden": _int(1, 65_536), "sim_time": MEMBRANE["sim_time"], "weight_scale": POSITIVE,
            "batch_size": COUNT, "gamma": UNIT, "eps_start": UNIT, "eps_end": UNIT, "eps_decay": UNIT,
            "learn_every": COUNT, "target_every": COUNT, "lr": POSITIVE, "replay_size": COUNT,
            "member_chunk": COUNT0},  # 0: the whole population in one update call
    "td3": {"steps": COUNT, "warmup_steps": COUNT0, "batch_size": COUNT, "gamma": UNIT, "tau": UNIT,
            "policy_delay": COUNT, "policy_noise": NON_NEGATIVE, "noise_clip": NON_NEGATIVE,
            "exploration_noise": NON_NEGATIVE, "actor_lr": POSITIVE, "critic_lr": POSITIVE, "hidden": _int(1, 65_536),
            "replay_size": COUNT, "eval_every": COUNT0, "eval_episodes": COUNT, "final_eval_episodes": COUNT,
            "eval_seed": SEED, "eval_parallel": COUNT, "sim_time": MEMBRANE["sim_time"], "weight_scale": POSITIVE,
            "memory_fraction": Bound(0.0, 1.0, low_open=True), "progress_every": COUNT},
}
# command-line options (and arguments) that take a number
OPTIONS = {"--workers": _int(1, MAX_PARALLEL), "--concurrency": _int(1, MAX_PARALLEL), "--trials": OPTUNA["trials"],
           "--top": _int(1, 1_000_000), "--limit": _int(1, 10_000_000), "trial id": _int(1),
           "--episodes": _int(1, 100_000), "--seed": SEED, "--port": _int(0, 65_535)}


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


def check_option(name: str, value: int | float | None) -> None:
    """A command-line option's value (None: not given) against OPTIONS."""
    if value is not None:
        check(name, value, OPTIONS[name])
