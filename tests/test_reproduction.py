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


def test_claims_say_yes_no_or_not_measured_from_the_data():
    rows = []
    for t, one_solved, two_solved in ((3, 1, 3), (5, 2, 1)):  # of 4 trials each: two-neuron above at T = 3 only
        rows += [_trial(t, "one-neuron", i < one_solved, 196.0 if i < one_solved else 50.0) for i in range(4)]
        rows += [_trial(t, "two-neuron", i < two_solved, 196.0 if i < two_solved else 50.0) for i in range(4)]
    trials = pd.DataFrame(rows)
    trials["solved"] = trials["solved"].astype("boolean")
    block = reproduction.claims_block(trials)
    lines = {line.split(" | ")[0].lstrip("| "): line for line in block.splitlines()[2:]}
    assert lines["one-neuron: the share crossing 195 rises with T (12.46% at T = 3 to 43.49% at T = 10)"].endswith(
        "| T = 3: 25.00%, T = 5: 50.00% | yes |")
    assert lines["two-neuron above one-neuron at every T"].endswith("| no |")
    assert lines["two-neuron 30.74% at T = 3"].endswith("| 75.00% | no: +44.3 points |")
    assert lines["one-neuron 20.22% at T = 5"].endswith("| 50.00% | no: +29.8 points |")
    assert lines["two-neuron at T = 5 above one-neuron at T = 10"].endswith("| n/a | not measured yet |")
