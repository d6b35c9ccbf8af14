"""Resumable snapshots of a TD3 population mid-training: what `TD3Population.snapshot` / `restore` write and read.

A snapshot holds everything the next step depends on, so that a population restored from it
trains on to the same floats as one that never stopped (a test kills one with SIGKILL and
compares): every torch module and optimizer the population holds (found by type, so a network or
optimizer added later is captured without a format change: weights, both target networks, Adam's
moments and step counts), the replay buffer (its filled rows, write positions, sampling streams
and unused draws), the exploration (numpy) and smoothing (torch) generators, every environment
mid-episode (`GymPopulation.state`), the observation normaliser, the evaluation curve, the
training returns, the counters, and the wall time spent so far. The file format is
`snnsweep.agents.snapshot_file`; its fingerprint covers the settings (all but those that change
no result: `IGNORED_SETTINGS`) and the members, so a snapshot of another configuration is never used.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn

from snnsweep.agents.matmul_copies import MatmulCopies
from snnsweep.agents.settings import TD3Settings
from snnsweep.agents.snapshot_file import SnapshotCorrupt, fingerprint, read_snapshot, write_snapshot

if TYPE_CHECKING:
    from snnsweep.agents.td3.algorithm import TD3Member
    from snnsweep.agents.td3.population import TD3Population

FORMAT = 1  # raise when the meaning of a snapshot's state changes: older ones are then not used
IGNORED_SETTINGS = ("snapshot_every", "progress_every")  # how often to snapshot or report changes no result


def population_fingerprint(settings: TD3Settings, members: Sequence[TD3Member]) -> str:
    values = {k: v for k, v in dataclasses.asdict(settings).items() if k not in IGNORED_SETTINGS}
    return fingerprint("td3", FORMAT, values, [dataclasses.asdict(m) for m in members])


def _of_type(pop: TD3Population, kind: type) -> dict[str, Any]:
    return {name: value for name, value in vars(pop).items() if isinstance(value, kind)}


def capture(pop: TD3Population, elapsed_s: float) -> dict[str, Any]:
    """The population's state, without the replay's rows (those are the snapshot's blocks)."""
    return {
        "modules": {name: m.state_dict() for name, m in _of_type(pop, nn.Module).items()},
        "optimizers": {name: o.state_dict() for name, o in _of_type(pop, torch.optim.Optimizer).items()},
        "explore_rngs": [rng.bit_generator.state for rng in pop.explore_rngs],
        "smooth_gens": [g.get_state() for g in pop.smooth_gens],
        "replay": pop.replay.state_dict(),
        "env": pop.env.state(),
        "obs_max": pop.normaliser.max_abs.detach().cpu().clone(),
        "active": pop.active.copy(),
        "errors": list(pop.errors),
        "episode_returns": [list(r) for r in pop.episode_returns],
        "eval_curve": [[list(point) for point in curve] for curve in pop.eval_curve],
        "env_steps": pop.env_steps,
        "critic_updates": pop.critic_updates,
        "last_losses": [pop.last_critic_loss.clone(), pop.last_actor_loss.clone()],
        "elapsed_s": float(elapsed_s),
    }


def restore(pop: TD3Population, state: dict[str, Any]) -> None:
    """Put `capture`'s state back into a freshly built population of the same fingerprint."""
    for kind, key in ((nn.Module, "modules"), (torch.optim.Optimizer, "optimizers")):
        held = _of_type(pop, kind)
        if set(held) != set(state[key]):
            raise SnapshotCorrupt(f"its {key} ({', '.join(sorted(state[key]))}) are not this population's")
        for name, obj in held.items():
            obj.load_state_dict(state[key][name])
    for copies in _of_type(pop, MatmulCopies).values():
        copies.refresh()  # the low-precision copies follow the restored masters
    for rng, saved in zip(pop.explore_rngs, state["explore_rngs"], strict=True):
        rng.bit_generator.state = saved
    for gen, saved in zip(pop.smooth_gens, state["smooth_gens"], strict=True):
        gen.set_state(saved)
    pop.replay.load_state_dict(state["replay"])
    pop.env.load_state(state["env"])
    pop.normaliser.max_abs = state["obs_max"].to(pop.device)
    pop.active = np.array(state["active"], dtype=bool)
    pop.errors = list(state["errors"])
    pop.episode_returns = [list(r) for r in state["episode_returns"]]
    pop.eval_curve = [[list(point) for point in curve] for curve in state["eval_curve"]]
    pop.env_steps = int(state["env_steps"])
    pop.critic_updates = int(state["critic_updates"])
    pop.last_critic_loss, pop.last_actor_loss = state["last_losses"]


def save(pop: TD3Population, path: Path, elapsed_s: float) -> int:
    """Write the population's snapshot to `path` (atomically); its size in bytes."""
    blocks = [pop.replay.filled_rows(p) for p in range(pop.num_members)]
    return write_snapshot(path, population_fingerprint(pop.settings, pop.members), capture(pop, elapsed_s), blocks)


def load(pop: TD3Population, path: Path) -> float:
    """Restore a freshly built population from the snapshot at `path`; the wall time its run had spent.

    Raises SnapshotError (the population is then half-restored: build a new one).
    """
    replay = pop.replay
    columns = replay.data.shape[-1]
    block_rows: list[int] = []

    def into(i: int, rows: int, cols: int) -> torch.Tensor:
        if not (i == len(block_rows) < pop.num_members and 0 <= rows <= replay.capacity and cols == columns):
            raise SnapshotCorrupt("its replay rows do not fit this population's buffer")
        block_rows.append(rows)
        return replay.filled_rows(i, rows)

    state = read_snapshot(path, population_fingerprint(pop.settings, pop.members), into)
    try:
        restore(pop, state)
    except (KeyError, ValueError, TypeError, IndexError, RuntimeError) as exc:
        raise SnapshotCorrupt(f"its state does not fit this population ({type(exc).__name__}: {exc})") from None
    if block_rows != [int(n) for n in replay.size]:
        raise SnapshotCorrupt("its replay sizes do not match its rows")
    return float(state["elapsed_s"])
