"""Test helper: a small real results database (SQLite, written through snnsweep.results' own API).

Three sweeps, the page types of the dashboards: a grid sweep (both timings, some trials failed,
running and pending, emulator scores on a few), a TD3 study (ann / snn-uniform / snn-random x 3
seeds with evaluation curves and spike rasters), and an Optuna sweep with a real Optuna study in
the same file. Two more with the edge cases of a smoke run: a finished TD3 sweep with eval_every = 0
and one training episode per seed, and Optuna rows of which two trials were pruned. Outcomes are synthetic but deterministic; the metrics come from the agents'
own `paper_metrics`, the raster file from the TD3 agent's own writer.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import optuna
from sqlalchemy import create_engine, text

from snnsweep.agents.common import paper_metrics
from snnsweep.agents.td3 import raster_npz
from snnsweep.results import connect
from snnsweep.results.store import (
    TrialRecord,
    claim_sweep,
    create_or_verify_sweep,
    mark_running,
    record_results,
    release_sweep,
    todo_trials,
)

GRID = "grid-demo"
TD3 = "td3-demo"
OPTUNA = "optuna-demo"
CARTPOLE_THRESHOLD = 195.0

GRID_ALPHAS = [0.0, 0.5, 1.0]
GRID_THRESHOLDS = [0.2, 0.6, 1.0]
GRID_TIMES = [3, 5, 7]
GRID_EPISODES = 120


def _trial(index: int, *, algorithm="dqn", env_id="CartPole-v0", variant="snn-uniform", network="snn", alpha=None,
           beta=None, threshold=None, sigma=0.0, sim_time=None, encoding=None, timing="reference", seed=0,
           budget=GRID_EPISODES, budget_unit="episodes", settings=None) -> dict:
    key = f"{algorithm}|{env_id}|{variant}|{alpha}|{beta}|{threshold}|{sigma}|{sim_time}|{encoding}|{timing}|{seed}"
    return dict(index=index, key=key, population=f"{sim_time}-{encoding}-{timing}", algorithm=algorithm,
                env_id=env_id, variant=variant, network=network, alpha=alpha, beta=beta, threshold=threshold,
                sigma=sigma, sim_time=sim_time, encoding=encoding, timing=timing, seed=seed, budget=budget,
                budget_unit=budget_unit, settings=settings or {})


def _create(engine, name: str, kind: str, algorithm: str, trials: list[dict]) -> tuple[int, dict[str, int]]:
    h = hashlib.sha256(name.encode()).hexdigest()
    sid = create_or_verify_sweep(engine, name=name, kind=kind, algorithm=algorithm, preset="test", spec_path="",
                                 spec_toml="", spec_json={}, spec_hash=h, trials=trials)
    claim_sweep(engine, sid)
    return sid, todo_trials(engine, sid)


def start_populations(engine, sid: int, trials: list[dict], ids: dict[str, int], recorded: list[int]) -> None:
    """Mark each population's recorded trials running in one statement, as the driver does (their shared
    start time is what the dashboards' busy time groups a population run by)."""
    by_pop: dict[str, list[int]] = {}
    for tr in trials:
        if ids[tr["key"]] in recorded:
            by_pop.setdefault(f"{tr['population']}|{tr['variant']}", []).append(ids[tr["key"]])
    for members in by_pop.values():
        mark_running(engine, sid, members)


def grid_returns(alpha: float, threshold: float, sim_time: int, encoding: str, timing: str, rng) -> list[float]:
    """A plausible learning curve: better with more decay, lower threshold, longer T, two-neuron input."""
    skill = 1.3 * alpha - 1.1 * threshold + 0.18 * sim_time + (0.45 if encoding == "two-neuron" else 0.0)
    skill -= 0.15 if timing == "chip" else 0.0
    ceiling = float(np.clip(40 + 160 * skill, 9, 200))
    ramp = np.minimum(1.0, np.arange(1, GRID_EPISODES + 1) / 30.0)
    r = 9 + (ceiling - 9) * ramp + rng.normal(0, 6, GRID_EPISODES)
    return [float(x) for x in np.clip(r, 8, 200)]


def build_grid(engine, checkpoint_dir: Path) -> None:
    rng = np.random.default_rng(0)
    trials = []
    for timing in ("reference", "chip"):
        for t in GRID_TIMES:
            for enc in ("one-neuron", "two-neuron"):
                for a in GRID_ALPHAS:
                    for th in GRID_THRESHOLDS:
                        trials.append(_trial(len(trials), alpha=a, beta=a, threshold=th, sim_time=t, encoding=enc,
                                             timing=timing))
    sid, ids = _create(engine, GRID, "grid", "dqn", trials)
    records, running = [], []
    for i, tr in enumerate(trials):
        tid = ids[tr["key"]]
        if i % 97 == 5:
            running.append(tid)
            continue
        if i % 89 == 7:
            continue  # stays pending
        if i % 71 == 3:
            records.append(TrialRecord(trial_id=tid, status="failed", error="loss became non-finite at episode 40",
                                       host="test", wall_time_s=1.0, env_steps=500, returns=[9.0] * 40, metric=None,
                                       solved=False, episodes_to_solve=None, firing_rates=[], extra={}))
            continue
        rets = grid_returns(tr["alpha"], tr["threshold"], tr["sim_time"], tr["encoding"], tr["timing"], rng)
        metric, solved, ets = paper_metrics(rets, CARTPOLE_THRESHOLD)
        rates = [float(0.02 + 0.2 * tr["alpha"] * (1.1 - tr["threshold"])), float(0.01 + 0.1 * tr["alpha"])]
        emu = None
        if tr["sim_time"] == 5 and tr["timing"] == "chip":  # a few scored on the emulator
            emu = {"float_return_mean": metric, "emulated_return_mean": metric * (0.7 + 0.3 * tr["alpha"]),
                   "retention": 0.7 + 0.3 * tr["alpha"], "energy_total_nj": 10.0 * (1 + 10 * rates[0]),
                   "energy_ann_nj": 45.0, "timing": "chip", "sim_time": tr["sim_time"]}
        records.append(TrialRecord(trial_id=tid, status="completed", error=None, host="test", wall_time_s=2.0,
                                   env_steps=int(sum(rets)), returns=rets, metric=metric, solved=solved,
                                   episodes_to_solve=ets, firing_rates=rates, extra={}, emulator=emu,
                                   emulator_episodes=5 if emu else None))
    start_populations(engine, sid, trials, ids, [r.trial_id for r in records])
    record_results(engine, sid, records, checkpoint_dir / GRID)
    mark_running(engine, sid, running)
    # leave the sweep 'running' so the page shows a live sweep (and its refresh tag)


TD3_ENV = "Pendulum-v1"
TD3_SEEDS = [0, 1, 2]
TD3_WIDTHS = (64, 48)
TD3_SIM_TIME = 5
TD3_RASTER_STEPS = 200


def td3_returns(variant: str, seed: int, rng) -> list[float]:
    base = {"ann": -700.0, "snn-uniform": -900.0, "snn-random": -600.0}[variant]
    n = 40 + seed  # seeds differ in episode counts (budgets are in steps)
    x = np.arange(n)
    return [float(v) for v in base - 700 * np.exp(-x / 12.0) + rng.normal(0, 40, n)]


def build_td3(engine, checkpoint_dir: Path) -> None:
    rng = np.random.default_rng(1)
    trials = []
    for variant in ("ann", "snn-uniform", "snn-random"):
        for seed in TD3_SEEDS:
            snn = variant != "ann"
            trials.append(_trial(len(trials), algorithm="td3", env_id=TD3_ENV, variant=variant,
                                 network="snn" if snn else "ann", alpha=0.5 if snn else None,
                                 beta=0.5 if snn else None, threshold=1.0 if snn else None,
                                 sigma=0.1 if variant == "snn-random" else 0.0, sim_time=TD3_SIM_TIME if snn else None,
                                 encoding="two-neuron" if snn else None, timing="reference", seed=seed,
                                 budget=10_000, budget_unit="steps"))
    sid, ids = _create(engine, TD3, "td3", "td3", trials)
    records = []
    for tr in trials:
        rets = td3_returns(tr["variant"], tr["seed"], rng)
        steps = list(range(1000, 10_001, 1000))
        curve = [[s, float(np.mean(rets[: max(1, int(len(rets) * s / 10_000))]) + 30 * tr["seed"])] for s in steps]
        snn = tr["network"] == "snn"
        artifacts = {}
        rates = []
        if snn:
            p = (0.05, 0.12) if tr["variant"] == "snn-random" else (0.03, 0.08)
            layers = [rng.random((TD3_RASTER_STEPS, TD3_SIM_TIME - 1, w)) < pi for w, pi in zip(TD3_WIDTHS, p)]
            artifacts["raster.npz"] = raster_npz(layers, TD3_SIM_TIME)
            rates = [float(layer.sum() / (layer.shape[0] * layer.shape[2] * TD3_SIM_TIME)) for layer in layers]
        final = curve[-1][1]
        records.append(TrialRecord(
            trial_id=ids[tr["key"]], status="completed", error=None, host="test", wall_time_s=3.0, env_steps=10_000,
            returns=rets, metric=final, solved=False, episodes_to_solve=None, firing_rates=rates,
            extra={"eval_curve": curve, "final_eval_mean": final, "final_eval_std": 12.0},
            checkpoint=b"not a real checkpoint", artifacts=artifacts))
    start_populations(engine, sid, trials, ids, [r.trial_id for r in records])
    record_results(engine, sid, records, checkpoint_dir / TD3)
    release_sweep(engine, sid, "completed")


OPTUNA_TRIALS = 12


def build_optuna(engine, url: str, checkpoint_dir: Path) -> None:
    rng = np.random.default_rng(2)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(study_name=OPTUNA, storage=url, direction="maximize",
                                sampler=optuna.samplers.RandomSampler(seed=0))
    params = []

    def objective(trial: optuna.Trial) -> float:
        a = trial.suggest_float("alpha", 0.1, 1.0)
        th = trial.suggest_float("threshold", 0.5, 3.0)
        t = trial.suggest_int("sim_time", 3, 7)
        sigma = trial.suggest_float("sigma", 0.0, 0.2)  # five parameters: Optuna's slice plot gets wide
        enc = trial.suggest_categorical("encoding", ["one-neuron", "two-neuron"])
        value = -400 + 300 * a - 80 * abs(th - 1.5) + 10 * t - 50 * sigma
        params.append((a, th, t, sigma, enc, value))
        return value

    study.optimize(objective, n_trials=OPTUNA_TRIALS)
    trials = [_trial(i, algorithm="td3", env_id="Hopper-v5", variant="snn-uniform", alpha=a, beta=a, threshold=th,
                     sim_time=t, sigma=sigma, encoding=enc, seed=0, budget=1000, budget_unit="steps")
              for i, (a, th, t, sigma, enc, _) in enumerate(params)]
    sid, ids = _create(engine, OPTUNA, "optuna", "td3", trials)
    records = []
    for tr, (*_, value) in zip(trials, params):
        rets = [float(value + v) for v in rng.normal(0, 20, 30)]
        records.append(TrialRecord(
            trial_id=ids[tr["key"]], status="completed", error=None, host="test", wall_time_s=1.0, env_steps=1000,
            returns=rets, metric=value, solved=False, episodes_to_solve=None,
            firing_rates=[float(0.1 * tr["alpha"]), float(0.05 * tr["threshold"])],
            extra={"eval_curve": [[500, value - 50], [1000, value]], "final_eval_mean": value,
                   "optuna_trial": tr["index"], "study": OPTUNA}))
    record_results(engine, sid, records, checkpoint_dir / OPTUNA)
    release_sweep(engine, sid, "completed")


SHORT_TD3 = "td3-short"
SHORT_TD3_ENV = "Hopper-v5"
PRUNED = "optuna-pruned"


def build_short_td3(engine, checkpoint_dir: Path) -> None:
    """A finished TD3 smoke-sized sweep: eval_every = 0 (no evaluation curve), one training episode per
    seed (a one-point curve; one pair for the t-test)."""
    trials = []
    for variant in ("ann", "snn-uniform", "snn-random"):
        for seed in (0, 1):
            snn = variant != "ann"
            trials.append(_trial(len(trials), algorithm="td3", env_id=SHORT_TD3_ENV, variant=variant,
                                 network="snn" if snn else "ann", alpha=0.5 if snn else None,
                                 beta=0.5 if snn else None, threshold=2.0 if snn else None,
                                 sigma=0.1 if variant == "snn-random" else 0.0, sim_time=5 if snn else None,
                                 encoding="two-neuron" if snn else None, seed=seed, budget=300, budget_unit="steps",
                                 settings={"eval_every": 0, "steps": 300}))
    sid, ids = _create(engine, SHORT_TD3, "td3", "td3", trials)
    records = [TrialRecord(
        trial_id=ids[tr["key"]], status="completed", error=None, host="test", wall_time_s=1.5, env_steps=300,
        returns=[float(-300 - 10 * i)], metric=float(-200 - i), solved=False, episodes_to_solve=None,
        firing_rates=[0.04, 0.09] if tr["network"] == "snn" else [],
        extra={"eval_curve": [], "final_eval_mean": float(-200 - i)}) for i, tr in enumerate(trials)]
    start_populations(engine, sid, trials, ids, [r.trial_id for r in records])
    record_results(engine, sid, records, checkpoint_dir / SHORT_TD3)
    release_sweep(engine, sid, "completed")


def build_pruned_optuna(engine, checkpoint_dir: Path) -> None:
    """An Optuna sweep's rows: 3 trials completed, 2 pruned by ASHA (no study: the page says so)."""
    trials = [_trial(i, algorithm="td3", env_id="Pendulum-v1", alpha=0.2 * (i + 1), beta=0.2 * (i + 1),
                     threshold=1.0, sim_time=5, encoding="two-neuron", budget=1000, budget_unit="steps")
              for i in range(5)]
    sid, ids = _create(engine, PRUNED, "optuna", "td3", trials)
    records = []
    for i, tr in enumerate(trials):
        pruned = i >= 3
        records.append(TrialRecord(
            trial_id=ids[tr["key"]], status="pruned" if pruned else "completed", error=None, host="test",
            wall_time_s=0.0 if pruned else 2.0, env_steps=500 if pruned else 1000, returns=[-900.0, -800.0],
            metric=None if pruned else -700.0 + i, solved=False, episodes_to_solve=None, firing_rates=[0.1, 0.05],
            extra={"optuna_trial": i, "study": PRUNED}))
    start_populations(engine, sid, trials, ids, [r.trial_id for r in records])
    record_results(engine, sid, records, checkpoint_dir / PRUNED)
    release_sweep(engine, sid, "completed")


def build_database(folder: Path) -> str:
    """Create the sweeps in `folder/results.db`; returns its URL."""
    folder.mkdir(parents=True, exist_ok=True)
    url = f"sqlite:///{folder / 'results.db'}"
    engine = connect(url)
    try:
        build_grid(engine, folder / "checkpoints")
        build_td3(engine, folder / "checkpoints")
        build_optuna(engine, url, folder / "checkpoints")
        build_short_td3(engine, folder / "checkpoints")
        build_pruned_optuna(engine, folder / "checkpoints")
    finally:
        engine.dispose()
    return url


_SHARED: dict[str, str] = {}


def shared_database(tmp_path_factory) -> str:
    """One database per test session, shared by the dashboards' test files (building it takes seconds)."""
    if "url" not in _SHARED:
        _SHARED["url"] = build_database(tmp_path_factory.mktemp("dashboards-db"))
    return _SHARED["url"]


def sql(url: str, query: str, **params) -> list:
    """Straight SQL on the file, independent of the loader the dashboards use."""
    engine = create_engine(url)
    try:
        with engine.connect() as c:
            return c.execute(text(query), params).all()
    finally:
        engine.dispose()


# --- a pair of sweeps shaped like the paper-scale CartPole runs ------------------------------------
# Two grid sweeps of one simulation time each (named so that the T = 10 one sorts first), every cell of
# an alpha = beta x threshold plane, both encodings, every model scored on the emulator in the chip's
# timing. At T = 3 the chip's one step of synaptic delay per layer leaves the readout silent, so every
# model gets the same emulated return (9.4): the case a page must say in words.
PAIR = {"pair-t10": 10, "pair-t3": 3}
PAIR_ALPHAS = [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]
PAIR_THRESHOLDS = [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]
SILENT_RETURN = 9.4  # the emulated return of a policy that never responds (CartPole's floor with one action)
ANN_ENERGY_NJ = 20.6


def build_pair(engine, checkpoint_dir: Path) -> None:
    rng = np.random.default_rng(3)
    for name, sim_time in PAIR.items():
        trials = [_trial(len(PAIR_ALPHAS) * len(PAIR_THRESHOLDS) * e + len(PAIR_THRESHOLDS) * i + k, alpha=a, beta=a,
                         threshold=th, sim_time=sim_time, encoding=enc)
                  for e, enc in enumerate(("one-neuron", "two-neuron"))
                  for i, a in enumerate(PAIR_ALPHAS) for k, th in enumerate(PAIR_THRESHOLDS)]
        sid, ids = _create(engine, name, "grid", "dqn", trials)
        records = []
        for tr in trials:
            rets = grid_returns(tr["alpha"], tr["threshold"], sim_time - 2, tr["encoding"], "reference", rng)
            metric, solved, ets = paper_metrics(rets, CARTPOLE_THRESHOLD)
            rates = [float(0.02 + 0.2 * tr["alpha"] * (1.1 - tr["threshold"])), float(0.01 + 0.1 * tr["alpha"])]
            float_return = float(np.mean(rets[-10:]))
            emulated = SILENT_RETURN if sim_time == 3 else float_return * (0.6 + 0.4 * tr["alpha"])
            emu = {"float_return_mean": float_return, "emulated_return_mean": emulated,
                   "retention": emulated / float_return, "energy_total_nj": 120.0 + 520.0 * rates[0] / 0.24,
                   "energy_ann_nj": ANN_ENERGY_NJ, "timing": "chip", "sim_time": sim_time}
            records.append(TrialRecord(trial_id=ids[tr["key"]], status="completed", error=None, host="test",
                                       wall_time_s=2.0, env_steps=int(sum(rets)), returns=rets, metric=metric,
                                       solved=solved, episodes_to_solve=ets, firing_rates=rates, extra={},
                                       emulator=emu, emulator_episodes=5))
        start_populations(engine, sid, trials, ids, [r.trial_id for r in records])
        record_results(engine, sid, records, checkpoint_dir / name)
        release_sweep(engine, sid, "completed")


_PAIR: dict[str, str] = {}


def pair_database(tmp_path_factory) -> str:
    """The paper-shaped pair in a database of its own (one per test session)."""
    if "url" not in _PAIR:
        folder = tmp_path_factory.mktemp("dashboards-pair")
        url = f"sqlite:///{folder / 'results.db'}"
        engine = connect(url)
        try:
            build_pair(engine, folder / "checkpoints")
        finally:
            engine.dispose()
        _PAIR["url"] = url
    return _PAIR["url"]
