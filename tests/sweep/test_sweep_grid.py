"""Grid expansion and populations: stable keys, ANN axes collapse, grouping by shape, caps, spreading over workers."""
from __future__ import annotations

from snnsweep.spec import find_spec, load_spec, parse_spec
from snnsweep.sweep.grid import expand
from snnsweep.sweep.populations import estimated_cost, split_populations
from snnsweep.sweep.worker import emulator_config

SPEC = """
[sweep]
name = "g"
kind = "grid"
algorithm = "dqn"
[agent]
episodes = 7
[grid]
alpha = [0.2, 0.4, 0.6]
beta = "alpha"
threshold = [0.5, 1.0]
sim_time = [3, 4]
encoding = ["one-neuron", "two-neuron"]
seed = [0, 1]
[execution]
population_size = 5
"""


def test_keys_are_stable_and_identify_parameters():
    a, b = expand(parse_spec(SPEC, "g.toml")), expand(parse_spec(SPEC.replace("[0.5, 1.0]", "[1.0, 0.5]"), "g.toml"))
    assert len(a) == 3 * 2 * 2 * 2 * 2
    assert {p.key for p in a} == {p.key for p in b}  # the key is the parameters, not the position
    assert a[0].key == "variant=snn,network=snn,seed=0,alpha=0.2,beta=0.2,threshold=0.5,sigma=0.0,sim_time=3,encoding=one-neuron,timing=reference"


def test_populations_group_by_shape_cap_and_spread():
    spec = parse_spec(SPEC, "g.toml")
    plans = expand(spec)
    pops = split_populations(spec, plans, list(range(100, 100 + len(plans))), workers=2)
    assert sorted(len(p.plans) for p in pops) == [2] * 4 + [5] * 8  # 4 shapes x 12 trials -> 5 + 5 + 2 each
    for p in pops:
        assert len({pl.shape for pl in p.plans}) == 1
        assert (p.settings.sim_time, p.settings.encoding) == (p.plans[0].sim_time, p.plans[0].encoding)
        assert p.settings.episodes == 7
    assert sorted(t for p in pops for t in p.trial_ids) == list(range(100, 100 + len(plans)))
    costs = [estimated_cost(p) for p in pops]  # longest first: the T = 4 chunks of 5, the T = 3 ones, then the 2s
    assert costs == sorted(costs, reverse=True) and costs[0] == 5 * max(p.plans[0].sim_time for p in pops)
    few = split_populations(spec, plans[:3], [1, 2, 3], workers=8)  # one shape, 3 trials, 8 workers
    assert sorted(len(p.plans) for p in few) == [1, 1, 1]


def test_td3_ann_collapses_and_members_carry_the_variant():
    spec = load_spec(find_spec("hopper", "td3"), "smoke")
    plans = expand(spec)
    assert [p.variant for p in plans] == ["ann", "snn-uniform", "snn-random"]
    pops = split_populations(spec, plans, [1, 2, 3], workers=1)
    assert [len(p.plans) for p in pops] == [3]  # TD3 mixes networks: the ANN member joins the spiking ones
    members = pops[0].members()
    assert [m.variant for m in members] == ["ann", "snn-uniform", "snn-random"]
    assert members[0].membrane is None
    assert [m.membrane.sigma for m in members[1:]] == [0.0, 0.1] and members[1].membrane.threshold == 2.0
    assert pops[0].settings.steps == 300 and pops[0].settings.env == "Hopper-v5"
    assert (pops[0].settings.sim_time, pops[0].settings.encoding) == (5, "two-neuron")  # the spiking members' shape
    cfg = emulator_config(pops[0], 2)
    assert (cfg.env_id, cfg.sim_time, cfg.encoding, cfg.readout) == ("Hopper-v5", 5, "two-neuron", "integrate")


def test_the_td3_paper_preset_trains_as_two_even_populations():
    """15 members (3 variants x 5 seeds) on two workers: 8 + 7, one per core, instead of three variant
    populations of 5 (two at once, then one alone: the cost of 10 members on one core)."""
    spec = load_spec(find_spec("hopper", "td3"), "paper")
    plans = expand(spec)
    pops = split_populations(spec, plans, list(range(len(plans))), workers=2)
    assert sorted(len(p.plans) for p in pops) == [7, 8]
    assert sorted(pl.variant for p in pops for pl in p.plans) == sorted(pl.variant for pl in plans)
    assert any({pl.network for pl in p.plans} == {"ann", "snn"} for p in pops)
    assert all(p.emulator_episodes == 10 for p in pops)


def test_failures_become_failed_records_with_their_reason():
    from snnsweep.agents.common import MemberResult
    from snnsweep.sweep.core import trial_records as _records
    from snnsweep.sweep.worker import WorkerOutcome

    spec = parse_spec(SPEC, "g.toml")
    pop = split_populations(spec, expand(spec)[:2], [7, 8], workers=1)[0]
    diverged = MemberResult(status="failed", error="loss or weights became NaN/inf at update 12", episode_returns=[9.0])
    ok = MemberResult(status="completed", episode_returns=[10.0], metric=None, firing_rates=[0.1, 0.2])
    recs = _records(pop, [WorkerOutcome(diverged, "h"), WorkerOutcome(ok, "h")])
    assert [(r.trial_id, r.status, r.error) for r in recs] == [
        (7, "failed", "loss or weights became NaN/inf at update 12"), (8, "completed", None)]
    try:
        raise RuntimeError("CUDA out of memory")
    except RuntimeError as exc:
        crashed = _records(pop, exc)
    assert [(r.trial_id, r.status, r.error) for r in crashed] == [
        (t, "failed", "population failed: RuntimeError: CUDA out of memory") for t in (7, 8)]


def test_a_trial_configuration_is_stored_once_and_the_emulator_reads_the_same_from_plan_and_row():
    """sim_time, encoding, timing and network are the row's columns only (not again in its settings JSON),
    and `snnsweep emulate` (from the row) rebuilds the network exactly as the worker (from the plan) did."""
    from snnsweep.emulator.trials import trial_config
    from snnsweep.results.schema import Trial
    from snnsweep.spec import GRID_OWNED_SETTINGS
    from snnsweep.sweep.core import trial_row
    from snnsweep.sweep.populations import settings_for

    for name, preset in (("cartpole", "smoke"), ("hopper", "smoke")):
        spec = load_spec(find_spec(name, "td3" if name == "hopper" else "grid"), preset)
        plans = expand(spec)
        pops = split_populations(spec, plans, list(range(1, len(plans) + 1)), workers=1)
        for pop in pops:
            for i, plan in enumerate(pop.plans):
                row = trial_row(spec.algorithm, pop.settings, plan, index=plan.index, key=plan.key, population=pop.label)
                assert not set(GRID_OWNED_SETTINGS) & set(row["settings"]), row["settings"]
                assert (row["sim_time"], row["encoding"], row["timing"], row["network"]) == \
                    (plan.sim_time, plan.encoding, plan.timing, plan.network)
                assert settings_for(spec, plan) == pop.settings  # the settings come back from the plan
                if plan.network == "snn":
                    assert trial_config(Trial(**row)) == emulator_config(pop, i)
                    # DQN's Q-values are a leaky membrane, TD3's actor integrates: as the agents train them
                    assert emulator_config(pop, i).readout == {"dqn": "leaky", "td3": "integrate"}[spec.algorithm]
