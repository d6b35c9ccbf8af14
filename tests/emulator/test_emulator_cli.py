"""`snnsweep emulate <trial-id>` and `emulate-checkpoint` on a real SQLite results database."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
from sqlalchemy.orm import Session
from typer.testing import CliRunner

from snnsweep.agents.common import state_dict_bytes
from snnsweep.cli import app
from snnsweep.errors import UserError
from snnsweep.results import EmulatorScore, Trial, connect, store
from snnsweep.snn import Membrane, SpikingNetwork
from support.cli import run_cli


def trial_row(i: int, network: str) -> dict:
    return dict(index=i, key=f"k{i}", population="p", algorithm="dqn", env_id="CartPole-v1", variant=network,
                network=network, alpha=0.5, beta=0.5, threshold=0.5, sigma=0.0, sim_time=5, encoding="one-neuron",
                timing="chip", seed=0, budget=10, budget_unit="episodes", settings={})


@pytest.fixture(scope="module")
def database(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("emu")
    db = str(root / "r.db")
    engine = connect(db)
    sweep_id = store.create_or_verify_sweep(engine, name="s", kind="grid", algorithm="dqn", preset="smoke",
                                            spec_path="x.toml", spec_toml="#", spec_json={}, spec_hash="h",
                                            trials=[trial_row(0, "snn"), trial_row(1, "ann"), trial_row(2, "snn")])
    net = SpikingNetwork([4, 32, 32, 2], [Membrane(0.5, 0.5, 0.5)], [5], sim_time=5, timing="chip")
    ckpt = state_dict_bytes(net.state_dict())
    with Session(engine) as s:
        ids = [t.id for t in s.query(Trial).order_by(Trial.index)]
    records = [store.TrialRecord(tid, "completed", None, "h", 1.0, 10, [1.0], None, False, None, [0.1, 0.1], {},
                                 checkpoint=ckpt) for tid in ids]
    store.record_results(engine, sweep_id, records, root / "checkpoints")
    with Session(engine) as s:
        tampered = s.get(Trial, ids[2]).checkpoint_path
    data = bytearray(ckpt)
    data[len(data) // 2] ^= 0xFF  # same size, one byte different
    Path(tampered).write_bytes(bytes(data))
    engine.dispose()
    return Path(db)


def test_emulate_scores_a_stored_trial_and_saves_it(database):
    result = CliRunner().invoke(app, ["emulate", "1", "--db", str(database), "--episodes", "3", "--save", "--json"])
    assert result.exit_code == 0, result.output
    score = json.loads(result.output)
    assert score["trial_id"] == 1 and score["episodes"] == 3 and score["timing"] == "chip"
    assert score["trained_timing"] == "chip" and len(score["emulated_returns"]) == 3
    engine = connect(str(database), create=False)
    with Session(engine) as s:
        row = s.query(EmulatorScore).filter_by(trial_id=1).one()
        assert row.episodes == 3 and row.scores["emulated_returns"] == score["emulated_returns"]
        assert row.retention == pytest.approx(score["retention"])
    engine.dispose()
    table = CliRunner().invoke(app, ["emulate", "1", "--db", str(database), "--episodes", "2", "--timing", "reference"])
    assert table.exit_code == 0 and "emulated return" in table.output and "reference / chip" in table.output


def test_emulate_reads_a_mode_ro_database_and_refuses_to_save_into_it(database):
    """?mode=ro: scoring reads it; --save is one error line before any scoring, and the file is unchanged."""
    before = database.read_bytes()
    url = f"sqlite:///{database}?mode=ro"
    read = CliRunner().invoke(app, ["emulate", "1", "--db", url, "--episodes", "1", "--json"])
    assert read.exit_code == 0 and json.loads(read.output)["trial_id"] == 1, read.output
    proc = run_cli("emulate", "1", "--db", url, "--episodes", "1", "--save")
    assert proc.returncode == 2 and proc.stderr.strip().splitlines() == [
        f"error: --db '{url}' asks for a read-only database (mode=ro), and this command stores results; drop ?mode=ro"
    ], proc.stderr
    assert database.read_bytes() == before


@pytest.mark.parametrize("trial, message", [
    ("2", "only spiking trials"),
    ("99", "no trial 99"),
    ("3", "sha256 mismatch"),
])
def test_emulate_refuses_what_it_cannot_score(database, trial, message):
    result = CliRunner().invoke(app, ["emulate", trial, "--db", str(database)])
    assert isinstance(result.exception, UserError) and message in str(result.exception)


def test_emulate_error_is_one_line_and_exit_2(database):
    proc = run_cli("emulate", "3", "--db", str(database), timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().startswith("error: checkpoint") and "sha256 mismatch" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_emulate_checkpoint_without_a_database(tmp_path):
    net = SpikingNetwork([4, 16, 16, 2], [Membrane(0.5, 0.5, 0.5)], [1], sim_time=4)
    path = tmp_path / "m.pt"
    path.write_bytes(state_dict_bytes(net.state_dict()))
    config = tmp_path / "c.json"
    config.write_text(json.dumps({"env_id": "CartPole-v1", "sim_time": 4}))
    result = CliRunner().invoke(app, ["emulate-checkpoint", str(path), "--config", str(config), "--episodes", "2", "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.output)["episodes"] == 2
    bad = CliRunner().invoke(app, ["emulate-checkpoint", str(path), "--config", "{not json"])
    assert isinstance(bad.exception, UserError) and "not valid JSON" in str(bad.exception)
