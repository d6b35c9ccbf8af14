"""Test helper for the reliability tests: a paper-size grid sweep written through snnsweep.results' API.

The outcomes are synthetic (a seeded random learning curve per trial) and only there to give the
dashboards something heavy enough to render for a few seconds, so that a test can interrupt them.
"""
from __future__ import annotations

import hashlib
import itertools

import numpy as np

from snnsweep.agents.common import paper_metrics
from snnsweep.results import connect
from snnsweep.results.store import (
    TrialRecord,
    claim_sweep,
    create_or_verify_sweep,
    record_results,
    release_sweep,
    todo_trials,
)

BIG = "big-grid"


def big_grid_db(path: str, episodes: int = 300, checkpoint_dir=None, side: int = 11) -> str:  # noqa: ANN001
    """A side x side x 4 x 2 grid (968 trials by default) with `episodes`-long curves, all completed; returns the path."""
    axis = np.round(np.linspace(0, 1, side), 1)
    grid = list(itertools.product(axis, axis,
                                  (3, 5, 7, 9), ("one-neuron", "two-neuron")))
    trials = [dict(index=i, key=f"a={a},th={th},T={t},{enc}", population=f"T{t}-{enc}", algorithm="dqn",
                   env_id="CartPole-v0", variant="snn", network="snn", alpha=float(a), beta=float(a), threshold=float(th),
                   sigma=0.0, sim_time=t, encoding=enc, timing="reference", seed=0, budget=episodes,
                   budget_unit="episodes", settings={}) for i, (a, th, t, enc) in enumerate(grid)]
    engine = connect(path)
    sid = create_or_verify_sweep(engine, name=BIG, kind="grid", algorithm="dqn", preset="test", spec_path="",
                                 spec_toml="", spec_json={}, spec_hash=hashlib.sha256(BIG.encode()).hexdigest(),
                                 trials=trials)
    claim_sweep(engine, sid)
    rng = np.random.default_rng(0)
    records = []
    for (a, th, t, _enc), tid in zip(grid, todo_trials(engine, sid).values(), strict=True):
        ceiling = float(np.clip(40 + 160 * (a - th + 0.1 * t), 9, 200))
        returns = np.clip(9 + (ceiling - 9) * np.minimum(1, np.arange(1, episodes + 1) / 50) + rng.normal(0, 5, episodes), 8, 200)
        metric, solved, to_solve = paper_metrics(returns.tolist(), 195.0)
        records.append(TrialRecord(tid, "completed", None, "h", 1.0, int(returns.sum()), returns.tolist(), metric,
                                   solved, to_solve, [float(rng.uniform(0.05, 0.5)), float(rng.uniform(0.05, 0.5))], {}))
    record_results(engine, sid, records, checkpoint_dir)
    release_sweep(engine, sid, "completed")
    engine.dispose()
    return path
