"""benchmarks/published_grid_points.py continues a run from its export alone: the points it holds are recorded
in a new database and not trained again; an export of another run is refused."""
from __future__ import annotations

import argparse
import importlib.util
import json
from pathlib import Path

import pytest

from snnsweep.results import connect, export_sweep, load_trials, store

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "published_grid_points.py"
NAME = "published-dsrl-T5-two-neuron"


@pytest.fixture(scope="module")
def script():
    spec = importlib.util.spec_from_file_location("published_grid_points", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _sweep(script, db: str, points, spec_hash: str = "a" * 64) -> int:  # noqa: ANN001
    """The sweep `train` records before it trains (its rows as `train` writes them)."""
    args = argparse.Namespace(sim_time=5, encoding="two-neuron", episodes=4)
    return store.create_or_verify_sweep(
        connect(db), name=NAME, kind="grid", algorithm="dqn", preset="published-code", spec_path="nb", spec_toml="",
        spec_json={"points": [list(p) for p in points]}, spec_hash=spec_hash,
        trials=[script.trial_row(i, a, t, args) for i, (a, t) in enumerate(points)])


def test_a_new_database_takes_the_points_of_the_export(script, tmp_path):
    points = [(0.1, 0.2), (0.5, 0.5), (0.9, 0.05)]
    first = str(tmp_path / "first.db")
    sweep_id = _sweep(script, first, points)
    trained = {1: [10.0, 200.0, 199.0, 198.0], 3: [9.0, 12.0, 30.0, 15.0]}  # trial ids 1 and 3: two of the three
    store.record_results(connect(first), sweep_id, [
        store.TrialRecord(tid, "completed", None, "h", 5.0, int(sum(r)), r, max(r), max(r) >= 195, 2 if max(r) >= 195 else None,
                          [], {"published_best_average": 1.0}) for tid, r in trained.items()], tmp_path / "ck")
    export = tmp_path / "published.csv.gz"
    export_sweep(first, NAME, export)

    second = str(tmp_path / "second.db")
    sweep_id = _sweep(script, second, points)
    assert script.restore_from_export(connect(second), sweep_id, NAME, str(export), tmp_path / "ck") == 2
    before, after = (load_trials(db, NAME).set_index("key").sort_index() for db in (first, second))
    assert list(after["status"]) == list(before["status"]) and sorted(after["status"]) == ["completed", "completed", "pending"]
    for col in ("metric", "solved", "returns", "env_steps", "episodes_to_solve", "extra"):
        assert json.dumps(list(after[col]), default=str) == json.dumps(list(before[col]), default=str), col
    # once recorded, a second restore finds nothing left to take
    assert script.restore_from_export(connect(second), sweep_id, NAME, str(export), tmp_path / "ck") == 0
    assert script.restore_from_export(connect(second), sweep_id, NAME, str(tmp_path / "none.csv.gz"), tmp_path) == 0

    other = str(tmp_path / "other.db")
    other_id = _sweep(script, other, points, spec_hash="b" * 64)  # other arguments: another run
    with pytest.raises(SystemExit, match="holds another run"):
        script.restore_from_export(connect(other), other_id, NAME, str(export), tmp_path / "ck")


def test_compare_pairs_the_two_exports_by_point(script, tmp_path, capsys):
    points = [(0.1, 0.2), (0.5, 0.5), (0.9, 0.05)]
    runs = {"theirs": {0: [200.0] * 3, 1: [10.0] * 3, 2: [196.0] * 3}, "ours": {0: [199.0] * 3, 1: [198.0] * 3}}
    exports = {}
    for side, trained in runs.items():
        db = str(tmp_path / f"{side}.db")
        sweep_id = _sweep(script, db, points)
        ids = list(load_trials(db, NAME).sort_values("key")["trial_id"])  # the same point on both sides
        store.record_results(connect(db), sweep_id, [
            store.TrialRecord(int(ids[i]), "completed", None, "h", 1.0, 3, r, max(r), max(r) >= 195, None, [], {})
            for i, r in trained.items()], tmp_path / "ck")
        exports[side] = tmp_path / f"{side}.csv.gz"
        export_sweep(db, NAME, exports[side])
    out = tmp_path / "compare.json"
    assert script.compare(argparse.Namespace(ours=str(exports["ours"]), theirs=str(exports["theirs"]), json=str(out))) == 0
    printed = capsys.readouterr().out
    assert "2 shared points: solved by snnsweep 2, by the published code 1 (both 1, only snnsweep 1, only published 0" in printed
    result = json.loads(out.read_text())
    assert result["pairs"] == 2 and result["diff_mean"] == pytest.approx(((199 - 200) + (198 - 10)) / 2)
    assert sorted(r["metric_published"] for r in result["rows"]) == [10.0, 200.0]
