"""TD3 snapshots: a population killed (SIGKILL, at a random step) and resumed from its last snapshot ends
with the result of one that ran through; a snapshot that is truncated, altered or of other settings is
never used (one notice line, training from zero)."""
import dataclasses
import io
import json
import os
import random
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from snnsweep.agents.snapshot_file import (
    MAGIC,
    SnapshotError,
    SnapshotMismatch,
    from_storable,
    read_snapshot,
    to_storable,
    write_snapshot,
)
from snnsweep.agents.td3 import TD3Member, TD3Settings, train_population
from snnsweep.agents.td3.algorithm import resolved
from support.cli import cli_argv, run_cli
from support.grid_specs import td3_spec
from support.processes import kill, wait_for

# a short real Pendulum-v1 run: the ring buffer (300) wraps before the end (500), snapshots (every 70)
# fall mid-episode (episodes are 200 steps), during warm-up (100) and after, between evaluations (every 150)
SHORT = dict(env="pendulum", steps=500, warmup_steps=100, hidden=(16, 12), batch_size=16, replay_size=300,
             eval_every=150, eval_episodes=1, final_eval_episodes=1, eval_parallel=1, snapshot_every=70,
             compile=False, progress_every=1)
MEMBERS = [TD3Member("ann", seed=3), TD3Member("snn-random", seed=4)]


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """The killed run (a subprocess) and the runs here use one thread: the same reductions, the same floats."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def outcome(results) -> list[tuple]:
    """What must not differ: every member's returns, evaluation curve, final evaluation, weights, counters."""
    return [(r.status, r.episode_returns, r.extra["eval_curve"], r.extra["final_eval_returns"], r.firing_rates,
             r.checkpoint, r.env_steps, r.extra["critic_updates"]) for r in results]


def on_cpu(**kw) -> TD3Settings:
    """Settings as a CPU population records them ("auto" resolved): what its snapshots' fingerprint covers."""
    return resolved(TD3Settings(**kw), "cpu")


@pytest.fixture(scope="module")
def ran_through():
    return outcome(train_population(TD3Settings(**SHORT), MEMBERS))


class Stop(Exception):
    pass


def stopped_at(settings: TD3Settings, step: int, path: Path) -> None:
    """Train with snapshots to `path` and stop (an exception from the progress callback) at `step`."""
    def progress(done: int, total: int) -> None:
        if done == step:
            raise Stop

    with pytest.raises(Stop):
        train_population(settings, MEMBERS, progress=progress, snapshot_path=path)


KILLED_RUN = """
import json, sys, torch
from snnsweep.agents.td3 import TD3Member, TD3Settings, train_population
torch.set_num_threads(1)
cfg, members, path = json.loads(sys.argv[1])
cfg["hidden"] = tuple(cfg["hidden"])
train_population(TD3Settings(**cfg), [TD3Member(v, seed=s) for v, s in members],
                 progress=lambda done, total: print(done, flush=True), snapshot_path=path)
"""


@pytest.mark.slow
def test_a_population_sigkilled_at_a_random_step_resumes_to_the_result_of_one_that_ran_through(tmp_path, ran_through):
    seed = int.from_bytes(os.urandom(4), "little")
    kill_at = random.Random(seed).randint(1, SHORT["steps"] - 60)
    path = tmp_path / "pop.snapshot"
    arg = json.dumps([SHORT, [[m.variant, m.seed] for m in MEMBERS], str(path)])
    proc = subprocess.Popen([sys.executable, "-c", KILLED_RUN, arg], stdout=subprocess.PIPE, text=True)
    try:
        for line in proc.stdout:
            if int(line) >= kill_at:
                proc.send_signal(signal.SIGKILL)  # the child steps on meanwhile: the kill lands anywhere, even mid-write
                break
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == -signal.SIGKILL, f"seed {seed}: the run ended before the kill at step {kill_at}"
    every = SHORT["snapshot_every"]
    resumed = train_population(TD3Settings(**SHORT), MEMBERS, snapshot_path=path)
    resumed_from = resumed[0].extra["resumed_from_step"]
    assert (resumed_from or 0) >= every * ((kill_at - 1) // every), f"seed {seed}: killed after {kill_at}"
    assert resumed_from is None or resumed_from % every == 0
    assert outcome(resumed) == ran_through, f"seed {seed}: killed after step {kill_at}, resumed at {resumed_from}"
    assert not list(tmp_path.glob(".*.tmp")), "the killed writer's temporary file was left behind"


@pytest.mark.slow
def test_a_hopper_population_resumed_mid_episode_equals_one_that_ran_through(tmp_path):
    """MuJoCo: the integration state (with the solver's warm start), TimeLimit's count and np_random come back."""
    hopper = TD3Settings(**{**SHORT, "env": "hopper", "steps": 320, "snapshot_every": 90, "eval_every": 0})
    through = outcome(train_population(hopper, MEMBERS))
    path = tmp_path / "hopper.snapshot"
    stopped_at(hopper, 250, path)
    resumed = train_population(hopper, MEMBERS, snapshot_path=path)
    assert resumed[0].extra["resumed_from_step"] == 180
    assert outcome(resumed) == through


@pytest.fixture(scope="module")
def snapshot_file(tmp_path_factory) -> Path:
    """A snapshot written at step 210 of SHORT (stopped at 250)."""
    path = tmp_path_factory.mktemp("snap") / "pop.snapshot"
    stopped_at(TD3Settings(**SHORT), 250, path)
    return path


def damaged(source: Path, target: Path, how: str) -> Path:
    data = bytearray(source.read_bytes())
    if how == "truncated":
        data = data[: len(data) // 2]
    elif how == "empty":
        data = bytearray()
    elif how == "not a snapshot":
        data = bytearray(b"PK\x03\x04" + bytes(200))
    else:  # one flipped bit: in the magic line, the header, the state, the replay rows (the end), the checksum
        at = {"magic": 0, "header": len(MAGIC) + 8 + 30, "checksum": len(data) - 1}.get(how)
        data[at if at is not None else int(float(how) * len(data))] ^= 0x10
    target.write_bytes(bytes(data))
    return target


def into_scratch(i: int, rows: int, columns: int) -> torch.Tensor:
    return torch.empty(rows, columns)


@pytest.mark.parametrize("how", ["truncated", "empty", "not a snapshot", "magic", "header", "0.3", "0.97", "checksum"])
def test_a_damaged_snapshot_is_detected(snapshot_file, tmp_path, how):
    from snnsweep.agents.td3.snapshot import population_fingerprint

    expected = population_fingerprint(on_cpu(**SHORT), MEMBERS)
    assert read_snapshot(snapshot_file, expected, into_scratch)["env_steps"] == 210  # the undamaged file reads
    with pytest.raises(SnapshotError):
        read_snapshot(damaged(snapshot_file, tmp_path / "bad.snapshot", how), expected, into_scratch)


def test_a_snapshot_of_other_settings_or_members_is_not_used(snapshot_file):
    from snnsweep.agents.td3.snapshot import population_fingerprint

    chosen = on_cpu(**SHORT).matmul_dtype  # what "auto" trains with here; the other dtype is other arithmetic
    other = "float32" if chosen == "bfloat16" else "bfloat16"
    others = [population_fingerprint(on_cpu(**{**SHORT, "gamma": 0.98}), MEMBERS),
              population_fingerprint(on_cpu(**{**SHORT, "steps": 600}), MEMBERS),
              population_fingerprint(on_cpu(**{**SHORT, "matmul_dtype": other}), MEMBERS),
              population_fingerprint(on_cpu(**SHORT), [MEMBERS[0], dataclasses.replace(MEMBERS[1], seed=5)]),
              population_fingerprint(on_cpu(**SHORT), MEMBERS[:1])]
    for fingerprint in others:
        with pytest.raises(SnapshotMismatch):
            read_snapshot(snapshot_file, fingerprint, into_scratch)
    # how often it snapshots or reports changes no result: such a snapshot is used
    same = population_fingerprint(on_cpu(**{**SHORT, "snapshot_every": 5, "progress_every": 9}), MEMBERS)
    assert same == population_fingerprint(on_cpu(**{**SHORT, "matmul_dtype": chosen}), MEMBERS)  # "auto" as resolved
    assert read_snapshot(snapshot_file, same, into_scratch)["env_steps"] == 210


@pytest.mark.slow
@pytest.mark.parametrize("how", ["truncated", "other settings"])
def test_training_from_a_snapshot_it_cannot_use_starts_from_zero_with_one_notice(
        snapshot_file, tmp_path, capsys, ran_through, how):
    path = tmp_path / "pop.snapshot"
    if how == "truncated":
        damaged(snapshot_file, path, how)
    else:
        stopped_at(TD3Settings(**{**SHORT, "gamma": 0.98}), 250, path)
    capsys.readouterr()
    results = train_population(TD3Settings(**SHORT), MEMBERS, snapshot_path=path)
    notices = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(notices) == 1 and notices[0].startswith(f"notice: snapshot {path} not used (")
    assert notices[0].endswith("training from step 0")
    assert results[0].extra["resumed_from_step"] is None and results[0].extra["snapshot_not_used"]
    assert outcome(results) == ran_through


SWEEP_SPEC = td3_spec("snap", snapshot_every=50)


def trial_results(db: Path) -> dict[str, tuple]:
    con = sqlite3.connect(db)
    try:
        rows = con.execute("SELECT key, status, returns, metric, checkpoint_sha256, json_extract(extra, '$.eval_curve'),"
                           " json_extract(extra, '$.resumed_from_step') FROM snn_trials").fetchall()
    finally:
        con.close()
    return {r[0]: r[1:] for r in rows}


@pytest.mark.slow
def test_a_sweep_whose_driver_is_killed_resumes_its_population_from_the_snapshot(tmp_path):
    """`snnsweep td3 spec.toml`: the driver (training inline) killed once its population wrote a snapshot;
    `snnsweep resume` trains those trials as the same population from the snapshot, to the results of a
    sweep that ran through, and leaves no snapshot behind."""
    spec = tmp_path / "snap.toml"
    spec.write_text(SWEEP_SPEC)
    through, killed = tmp_path / "through", tmp_path / "killed"
    run = run_cli("td3", str(spec), "--executor", "inline", folder=through, timeout=600, cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    folder = killed / "st" / "snapshots" / "snap"
    proc = subprocess.Popen(cli_argv("td3", str(spec), "--executor", "inline", folder=killed), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        wait_for(proc, lambda: any(folder.glob("*.snapshot")), "the first snapshot", timeout=300)
        kill(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    res = run_cli("resume", "snap", "--executor", "inline", folder=killed, timeout=600, cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert "4 completed, 0 failed of 4" in res.stdout
    expected, got = trial_results(through / "r.db"), trial_results(killed / "r.db")
    assert {k: v[:5] for k, v in got.items()} == {k: v[:5] for k, v in expected.items()}
    resumed = sorted(v[5] for v in got.values() if v[5] is not None)
    assert len(resumed) == 2 and resumed[0] == resumed[1] and resumed[0] % 50 == 0, got  # one population, mid-run
    assert not folder.exists(), list(folder.iterdir())


def test_the_state_comes_back_with_its_types(tmp_path):
    state = {"f32": np.float32(-0.39657214), "i64": np.int64(2**40), "arr": np.arange(6, dtype=np.float64).reshape(2, 3),
             "flags": np.array([True, False]), "gen": np.random.default_rng(7).bit_generator.state, "pair": (1, 2.5),
             "big": 2**100, "none": None, "curve": [[10, -3.25]], "t": torch.arange(3)}
    back = from_storable(torch.load(io.BytesIO(_saved(to_storable(state))), weights_only=True))
    assert type(back["f32"]) is np.float32 and back["f32"] == state["f32"]
    assert type(back["i64"]) is np.int64 and back["i64"] == 2**40
    assert back["arr"].dtype == np.float64 and np.array_equal(back["arr"], state["arr"])
    assert back["flags"].dtype == bool and back["pair"] == (1, 2.5) and back["big"] == 2**100
    assert back["gen"] == state["gen"] and back["curve"] == [[10, -3.25]] and torch.equal(back["t"], state["t"])
    rows = [torch.randn(5, 3), torch.randn(0, 3), torch.randn(4, 3)]
    write_snapshot(tmp_path / "s", "fp", state, rows)
    got = [torch.full((r.shape[0], 3), float("nan")) for r in rows]
    read_snapshot(tmp_path / "s", "fp", lambda i, n, c: got[i])
    assert all(torch.equal(a, b) for a, b in zip(rows, got))


def _saved(obj) -> bytes:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()
