"""docs/REPRODUCTION.md's numbers are the exports' numbers: regenerating its tables changes nothing."""
from __future__ import annotations

import pandas as pd
import pytest

from snnsweep import reproduction
from snnsweep.dashboards import paper_values


def test_document_matches_the_exports():
    document = reproduction.DOC.read_text()
    trials = reproduction.load_grid()
    assert reproduction.fill(document, trials) == document, "run: python -m snnsweep.reproduction"
    for name in reproduction.BLOCKS:  # every generated table is in the document
        assert f"<!-- generated: {name} -->" in document


def _trial(t: int, encoding: str, solved: bool | None, metric: float | None, status: str = "completed") -> dict:
    return {"network": "snn", "status": status, "sim_time": t, "encoding": encoding, "timing": "reference",
            "solved": solved, "metric": metric, "env_steps": 1000, "emulator": None, "emulator_retention": None}


def test_table1_counts_the_plane_against_the_paper():
    trials = pd.DataFrame([
        _trial(3, "one-neuron", True, 196.0), _trial(3, "one-neuron", False, 40.0),
        _trial(3, "one-neuron", False, 20.0), _trial(3, "one-neuron", None, None, status="failed"),
        _trial(3, "two-neuron", True, 199.0),
    ])
    trials["solved"] = trials["solved"].astype("boolean")
    t1 = reproduction.table1(trials).set_index("encoding")
    one = t1.loc["one-neuron"]
    assert (one["trials"], one["solved"]) == (4, 1)  # a failed trial counts as not crossing, as in the paper's plane
    assert one["ours %"] == pytest.approx(25.0)
    assert one["paper %"] == paper_values.TABLE1[3]["one-neuron"]
    assert one["difference (points)"] == pytest.approx(25.0 - 12.46)
    assert one["mean metric (Fig. 4)"] == pytest.approx((196 + 40 + 20) / 3)
    assert t1.loc["two-neuron", "ours %"] == pytest.approx(100.0)
    block = reproduction.table1_block(trials)
    assert "| 3 | one-neuron | 4 | 1 | 25.00 | 12.46 | +12.54 | 85.3 |" in block


def test_fill_rewrites_only_the_generated_blocks():
    doc = "intro\n<!-- generated: table1 -->\nstale\n<!-- end: table1 -->\noutro\n"
    out = reproduction.fill(doc, pd.DataFrame())
    assert out == "intro\n<!-- generated: table1 -->\nNo exported CartPole results yet.\n<!-- end: table1 -->\noutro\n"
    with pytest.raises(ValueError, match="unknown generated block"):
        reproduction.fill("<!-- generated: nope -->\nx\n<!-- end: nope -->", pd.DataFrame())
