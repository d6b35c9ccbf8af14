"""Grid expansion: a validated spec becomes its list of trials, each with a stable key.

A trial's key is its canonical parameters (not its position), so the same trial is recognised
across runs of a sweep, and a member's result depends only on its key (configuration + seed).
ANN trials have no membrane, simulation time or encoding: those axes collapse for them.
"""
from __future__ import annotations

import itertools
from dataclasses import asdict, dataclass
from typing import Any

from snnsweep.spec import AXES, SweepSpec


@dataclass(frozen=True)
class TrialPlan:
    """One point of the grid: everything a member needs besides the sweep-wide agent settings."""

    index: int
    variant: str
    network: str  # snn | ann
    seed: int
    alpha: float | None = None
    beta: float | None = None
    threshold: float | None = None
    sigma: float | None = None
    sim_time: int | None = None
    encoding: str | None = None
    timing: str | None = None

    @property
    def key(self) -> str:
        parts = [f"{k}={v}" for k, v in asdict(self).items() if k != "index" and v is not None]
        return ",".join(parts)

    @property
    def shape(self) -> tuple[Any, ...]:
        """Members that share a shape can train in one population (identical tensor shapes and settings)."""
        return (self.network, self.sim_time, self.encoding, self.timing)

    @property
    def shape_label(self) -> str:
        if self.network == "ann":
            return "ann"
        return f"{self.network}-T{self.sim_time}-{self.encoding}-{self.timing}"


def expand(spec: SweepSpec) -> list[TrialPlan]:
    """Every trial of the spec in grid order (deduplicated: ANN trials ignore the membrane axes)."""
    names = [a for a in AXES if a in spec.axes]
    plans: list[TrialPlan] = []
    seen: set[str] = set()
    for values in itertools.product(*(spec.axes[a] for a in names)):
        point = dict(zip(names, values))
        variant = spec.variants[point["variant"]]
        seed = int(point.get("seed", 0))
        if variant.network == "ann":
            plan = TrialPlan(index=len(plans), variant=variant.name, network="ann", seed=seed)
        else:
            alpha = float(point["alpha"])
            sigma = variant.sigma if variant.sigma is not None else float(point.get("sigma", 0.0))
            plan = TrialPlan(
                index=len(plans), variant=variant.name, network="snn", seed=seed,
                alpha=alpha, beta=alpha if spec.beta_tied else float(point.get("beta", alpha)),
                threshold=float(point["threshold"]), sigma=float(sigma), sim_time=int(point["sim_time"]),
                encoding=str(point["encoding"]), timing=str(point.get("timing", "reference")),
            )
        if plan.key in seen:
            continue
        seen.add(plan.key)
        plans.append(plan)
    return plans
