"""Populations: trials of one shape trained together as one Ray task.

Trials group by shape (network, simulation time, encoding, timing: identical tensor shapes and
settings); a group is cut into chunks of at most `population_size` members, and chunks are split
further while there are fewer of them than workers, so every CPU has work. Splitting never changes
a result: a member depends only on its configuration and seed.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from snnsweep.spec import GRID_OWNED_SETTINGS, SweepSpec
from snnsweep.sweep.algorithms import Algorithm, get_algorithm
from snnsweep.sweep.grid import TrialPlan


@dataclass
class Population:
    """One unit of work: the settings shared by all its members, and which trial each member is."""

    label: str
    algorithm: str
    settings: Any  # the agent's settings dataclass
    plans: list[TrialPlan]
    trial_ids: list[int]
    emulator_episodes: int = 0
    snapshot: str | None = None  # where training keeps its resumable snapshot (snnsweep.sweep.snapshots)

    def members(self) -> list[Any]:
        algo = get_algorithm(self.algorithm)
        return [make_member(algo, p) for p in self.plans]


def settings_for(spec: SweepSpec, plan: TrialPlan) -> Any:
    """The agent settings of a trial: the spec's [agent] table plus the trial's shape."""
    algo = get_algorithm(spec.algorithm)
    fields = algo.settings_fields()
    values = dict(spec.agent)
    shape = {"network": plan.network, "sim_time": plan.sim_time, "encoding": plan.encoding, "timing": plan.timing}
    for key in GRID_OWNED_SETTINGS:
        if key in fields and shape.get(key) is not None:
            values[key] = shape[key]
    return algo.make_settings(values)


def settings_json(settings: Any) -> dict[str, Any]:
    """A trial's settings as its row stores them: without what its grid point decides (GRID_OWNED_SETTINGS),
    which the row holds once, in its own columns; settings_for() puts them back from the plan."""
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(settings).items()
            if k not in GRID_OWNED_SETTINGS}


def budget_of(algo: Algorithm, settings: Any) -> int:
    return int(getattr(settings, algo.budget_field))


def make_member(algo: Algorithm, plan: TrialPlan) -> Any:
    from snnsweep.snn import Membrane  # torch on first use: the driver plans populations, its workers train them

    membrane = None
    if plan.network == "snn":
        membrane = Membrane(alpha=plan.alpha, beta=plan.beta, threshold=plan.threshold, sigma=plan.sigma or 0.0)
    member_type = getattr(algo.load(), algo.member_class)
    kwargs: dict[str, Any] = {"membrane": membrane, "seed": plan.seed}
    if "variant" in {f.name for f in dataclasses.fields(member_type)}:
        kwargs["variant"] = plan.variant
    return member_type(**kwargs)


def split_populations(
    spec: SweepSpec, plans: Sequence[TrialPlan], trial_ids: Sequence[int], workers: int,
    keep: Sequence[Sequence[int]] = (),
) -> list[Population]:
    """Group `plans` by shape, cap each chunk at the spec's population_size, spread over `workers`;
    costliest first (longest processing time first: a long population submitted last finishes alone).

    `keep`: groups of trial ids (of one shape) that stay one population each, as they are (populations
    that left a snapshot to continue from); a group with a trial not in `trial_ids` is not kept.
    """
    cap = spec.execution.population_size
    by_id = dict(zip(trial_ids, plans, strict=True))
    kept = [[(by_id[t], t) for t in group] for group in keep if group and all(t in by_id for t in group)]
    taken = {t for group in kept for _, t in group}
    # ANN members join the spiking members where the algorithm mixes networks and there is one spiking
    # shape: fewer, evenly sized populations (15 TD3 members on two workers: 8 + 7, not 5 + 5 then 5)
    snn_shapes = {plan.shape for plan in plans if plan.network == "snn"}
    joined = next(iter(snn_shapes)) if get_algorithm(spec.algorithm).mixes_networks and len(snn_shapes) == 1 else None
    groups: dict[tuple[Any, ...], list[tuple[TrialPlan, int]]] = {}
    for plan, tid in zip(plans, trial_ids, strict=True):
        if tid not in taken:
            groups.setdefault(joined if joined and plan.network == "ann" else plan.shape, []).append((plan, tid))
    chunks: list[list[tuple[TrialPlan, int]]] = []
    for members in groups.values():
        chunks.extend(members[i : i + cap] for i in range(0, len(members), cap))
    while len(chunks) + len(kept) < workers:
        largest = max(range(len(chunks)), key=lambda i: len(chunks[i]), default=None)
        if largest is None or len(chunks[largest]) < 2:
            break
        big = chunks.pop(largest)
        half = (len(big) + 1) // 2
        chunks[largest:largest] = [big[:half], big[half:]]
    chunks = kept + chunks
    pops = []
    for n, chunk in enumerate(chunks):
        # the population's shape (simulation time, encoding, timing) is its spiking members'
        first = next((p for p, _ in chunk if p.network == "snn"), chunk[0][0])
        pops.append(
            Population(
                label=f"{first.shape_label}#{n}", algorithm=spec.algorithm,
                settings=with_compile(settings_for(spec, first), spec.execution.compile),
                plans=[p for p, _ in chunk], trial_ids=[t for _, t in chunk],
                emulator_episodes=spec.execution.emulator_episodes if first.network == "snn" else 0,
            )
        )
    pops.sort(key=estimated_cost, reverse=True)  # stable: equal costs keep grid order
    return pops


def with_compile(settings: Any, mode: Any) -> Any:
    """The settings a population trains with: the spec's [execution] compile choice, for agents that compile."""
    if "compile" in {f.name for f in dataclasses.fields(settings)}:
        return dataclasses.replace(settings, compile=mode)
    return settings


def estimated_cost(pop: Population) -> float:
    """Relative training cost of a population, for ordering only: the sum over members of simulation steps
    per inference (a spiking network runs T - 1 layer updates per action; an ANN one pass). The budget
    (episodes or steps) is sweep-wide, so it does not change the order."""
    return sum(p.sim_time if p.network == "snn" and p.sim_time else 1 for p in pop.plans)
