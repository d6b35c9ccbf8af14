"""`snnsweep import`: a sweep rebuilt from its export in a new database, and `resume` trains only what the export
lacked, to the results the original run gave; bad imports are one line and write nothing."""
from __future__ import annotations

import gzip
import io
import json
from pathlib import Path

import pandas as pd
import pytest

from snnsweep.results import connect, load_sweeps, load_trials
from snnsweep.results.export import HEADER
from support.cli import only_line, run_cli
from support.grid_specs import grid_spec, td3_spec

NAME = "restore-test"
# four trials in two populations of two: a population's members train together, so the two trials left
# without a result are one whole population, which trains on resume exactly as it did in the first run
SPEC = grid_spec(NAME, [0.5, 1.0], episodes=40, threshold=(0.25, 0.75), population_size=2).replace(
    "population_size = 2", "population_size = 2\nemulator_episodes = 2")
OUTCOMES = ["status", "metric", "solved", "episodes_to_solve", "returns", "firing_rates", "env_steps"]


@pytest.fixture(scope="module")
def original(tmp_path_factory):
    """The sweep trained through, and its export."""
    folder = tmp_path_factory.mktemp("restore")
    (folder / "spec.toml").write_text(SPEC)
    db = str(folder / "first.db")
    proc = run_cli("grid", str(folder / "spec.toml"), "--db", db, "--storage", str(folder / "st"),
                   "--executor", "inline", "--dashboards", str(folder / "dash"), timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert run_cli("export", NAME, "--db", db, "--out", str(folder / "full.csv.gz")).returncode == 0
    return folder, db


def _rewrite(src, dst, edit) -> None:
    """An export with its header record and its trial rows (text cells) changed by `edit(record, frame)`."""
    first, _, body = gzip.decompress(src.read_bytes()).decode().partition("\n")
    record = json.loads(first[len(HEADER):])
    frame = pd.read_csv(io.StringIO(body), dtype=object, keep_default_na=False)
    edit(record, frame)
    dst.write_bytes(gzip.compress((HEADER + json.dumps(record) + "\n" + frame.to_csv(index=False)).encode()))


def _mid_run(record, frame) -> None:
    """The export as a run half done would have written it: the second population still pending."""
    late = frame["index"].astype(int) >= 2  # populations are cut from the grid in order
    for col in ["metric", "solved", "episodes_to_solve", "env_steps", "wall_time_s", "finished_at", "returns",
                "firing_rates", "firing_rate_l1", "firing_rate_l2", "emulator", "emulator_retention"]:
        frame.loc[late, col] = ""
    frame.loc[late, "status"] = "pending"
    record["status"] = "interrupted"


def _outcomes(db: str) -> pd.DataFrame:
    return load_trials(db, NAME).set_index("key").sort_index()[OUTCOMES]


def test_import_then_resume_trains_only_what_the_export_lacked(original, tmp_path):
    folder, first = original
    half = tmp_path / "half.csv.gz"
    _rewrite(folder / "full.csv.gz", half, _mid_run)
    db = str(tmp_path / "new.db")
    proc = run_cli("import", str(half), "--db", db)
    assert proc.returncode == 0, proc.stderr
    assert f"imported {NAME}: 4 trials (2 completed, 2 pending)" in proc.stdout
    assert f"snnsweep resume {NAME} --db {db}" in proc.stdout
    imported = load_trials(db, NAME)
    assert sorted(imported["status"]) == ["completed", "completed", "pending", "pending"]
    assert load_sweeps(db).set_index("sweep").loc[NAME, "status"] == "interrupted"

    proc = run_cli("resume", NAME, "--db", db, "--storage", str(tmp_path / "st"), "--executor", "inline",
                   "--dashboards", str(tmp_path / "dash"), timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "4 completed, 0 failed of 4 (2 trained now)" in proc.stdout
    # the imported results kept to the bit, the retrained ones as the first run gave them
    pd.testing.assert_frame_equal(_outcomes(db), _outcomes(first), check_exact=True)
    assert load_sweeps(db).set_index("sweep").loc[NAME, "status"] == "completed"


def test_a_whole_export_imports_as_completed_with_its_emulator_scores(original, tmp_path):
    folder, first = original
    db = str(tmp_path / "new.db")
    assert run_cli("import", str(folder / "full.csv.gz"), "--db", db).returncode == 0
    again, before = load_trials(db, NAME).set_index("key").sort_index(), load_trials(first, NAME).set_index("key").sort_index()
    pd.testing.assert_frame_equal(again[OUTCOMES], before[OUTCOMES], check_exact=True)
    assert again["checkpoint_path"].isna().all()  # an export holds no checkpoints
    assert all(again["emulator"]) and list(again["emulator"]) == list(before["emulator"])
    assert list(again["emulator_retention"]) == list(before["emulator_retention"])
    assert load_sweeps(db).set_index("sweep").loc[NAME, "status"] == "completed"


@pytest.mark.parametrize("edit, message", [
    (lambda r, f: r.update(kind="optuna"), "only grid and td3 sweeps can be imported"),
    (lambda r, f: r.update(spec_hash="0" * 64), "no longer validates to the hash it was exported with"),
    (lambda r, f: f.__setitem__("key", f["key"].str.replace("alpha=0.5", "alpha=0.55")),
     "exported trials are not in the sweep's spec"),
], ids=["optuna", "hash", "unknown-trial"])
def test_a_bad_import_is_one_line_and_writes_nothing(original, tmp_path, edit, message):
    folder, _ = original
    bad = tmp_path / "bad.csv.gz"
    _rewrite(folder / "full.csv.gz", bad, edit)
    db = tmp_path / "new.db"
    proc = run_cli("import", str(bad), "--db", str(db))
    assert proc.returncode == 2 and message in only_line(proc.stderr)
    assert not db.exists() or load_sweeps(str(db)).empty


def test_importing_a_sweep_the_database_has_is_refused(original):
    folder, first = original
    proc = run_cli("import", str(folder / "full.csv.gz"), "--db", first)
    assert proc.returncode == 2 and "already has a sweep named 'restore-test'" in only_line(proc.stderr)
    assert len(load_sweeps(first)) == 1


def test_a_td3_import_brings_its_spike_rasters_and_the_dashboards_draw_them(tmp_path):
    """A real TD3 sweep's export carries each spiking member's raster; imported with --storage, the files are
    written there byte for byte, recorded with their hashes, and the imported sweep's Fig. 6 is the original's."""
    from snnsweep.dashboards import site, td3
    from snnsweep.results.artifacts import recorded

    (tmp_path / "spec.toml").write_text(td3_spec("td3-restore", steps=200))
    first = tmp_path / "first"
    proc = run_cli("td3", str(tmp_path / "spec.toml"), "--executor", "inline", folder=first, timeout=600)
    assert proc.returncode == 0, proc.stderr
    db = f"sqlite:///{first / 'r.db'}"
    export = tmp_path / "td3.csv.gz"
    assert run_cli("export", "td3-restore", "--db", db, "--out", str(export)).returncode == 0

    new_db, storage = tmp_path / "new.db", tmp_path / "elsewhere"
    proc = run_cli("import", str(export), "--db", str(new_db), "--storage", str(storage))
    assert proc.returncode == 0, proc.stderr
    def rasters(url: str) -> dict[str, tuple[str, str]]:  # trial key -> (path, sha256) of its raster
        engine = connect(url)
        try:
            key = load_trials(engine, "td3-restore").set_index("trial_id")["key"]
            return {key[t]: (path, sha) for t, _, path, sha in recorded(engine, "td3-restore", "raster.npz")}
        finally:
            engine.dispose()

    before, after = rasters(db), rasters(str(new_db))
    assert len(before) == 2 and set(after) == set(before)  # the two spiking members'
    for key, (path, sha) in after.items():
        assert Path(path).parent == storage.resolve() / "checkpoints" / "td3-restore"
        assert sha == before[key][1] and Path(path).read_bytes() == Path(before[key][0]).read_bytes()

    figures = []
    for url in (db, str(new_db)):
        trials = load_trials(url, "td3-restore")
        figures.append(td3.best_raster_figure(trials, "Pendulum-v1", "snn-uniform", site._raster_locator(url, "td3-restore")))
    assert figures[0] is not None and [t.source for t in figures[1].data] == [t.source for t in figures[0].data]

    # an import that fails after its rasters were written leaves neither them nor a sweep behind: the
    # database refuses the artifact rows (a real SQLite trigger), then the storage folder cannot be made
    refusing, storage2 = tmp_path / "refusing.db", tmp_path / "storage2"
    engine = connect(str(refusing))
    with engine.begin() as conn:
        conn.exec_driver_sql("CREATE TRIGGER no_artifacts BEFORE INSERT ON snn_artifacts "
                             "BEGIN SELECT RAISE(ABORT, 'artifacts refused'); END")
    engine.dispose()
    proc = run_cli("import", str(export), "--db", str(refusing), "--storage", str(storage2))
    line = only_line(proc.stderr)
    assert proc.returncode == 2 and "failed in the database (artifacts refused)" in line and "nothing was imported" in line
    assert load_sweeps(str(refusing)).empty
    written = storage2 / "checkpoints" / "td3-restore"
    assert written.is_dir() and not any(written.iterdir())  # the rasters written before the refusal are gone

    (tmp_path / "a-file").write_text("not a folder")
    proc = run_cli("import", str(export), "--db", str(tmp_path / "third.db"), "--storage", str(tmp_path / "a-file"))
    line = only_line(proc.stderr)
    assert proc.returncode == 2 and "cannot write its spike rasters under" in line and "nothing was imported" in line
    assert load_sweeps(str(tmp_path / "third.db")).empty
