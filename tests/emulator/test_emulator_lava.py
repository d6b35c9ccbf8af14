"""The integer engine against vectors recorded with Lava 0.10.0 (tools/lava_vectors.py), without Lava."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from snnsweep.emulator.engine import ChipEngine, ChipLayer, effective_bias, lava_weights
from support.paths import DATA

VECTORS = json.loads((DATA / "lava" / "vectors.json").read_text())
CASES = {c["name"]: c for c in VECTORS["cases"]}


def chip_layers(case: dict) -> list[ChipLayer]:
    layers = []
    for spec in case["layers"]:
        n = len(spec["bias_mant"])
        w = None if spec["weights"] is None else lava_weights(np.asarray(spec["weights"])).T  # Lava is [out, in]
        layers.append(ChipLayer(
            du=np.full(n, spec["du"]), dv=np.full(n, spec["dv"]), vth=np.full(n, spec["vth"]),
            weights=w, weight_exp=spec["weight_exp"],
            bias=effective_bias(np.asarray(spec["bias_mant"]), np.asarray(spec["bias_exp"])),
        ))
    return layers


def inputs_of(case: dict, batch: int = 1) -> torch.Tensor | None:
    if case["input"] is None:
        return None
    spikes = torch.as_tensor(np.asarray(case["input"]).T)  # [steps, n_in]
    return spikes.unsqueeze(1).expand(-1, batch, -1)


def test_vectors_come_from_lava_0_10():
    assert VECTORS["lava_nc"] == "0.10.0"
    assert VECTORS["run_cfg"] == 'Loihi2SimCfg(select_tag="fixed_pt")'
    assert len(CASES) >= 10


@pytest.mark.parametrize("name", sorted(CASES))
def test_engine_matches_lava_bit_for_bit(name):
    case = CASES[name]
    batch = 3  # identical rows: the batch axis must not mix inferences
    engine = ChipEngine(chip_layers(case))
    _, rec = engine.run(case["steps"], inputs=inputs_of(case, batch), batch=batch, record="trace")
    for li, expected in enumerate(case["record"]):
        for var in ("u", "v", "s"):
            got = rec.trace[li][var].numpy()  # [steps, B, N]
            want = np.asarray(expected[var])
            for b in range(batch):
                mismatch = np.argwhere(got[:, b] != want)
                assert mismatch.size == 0, f"{name} layer {li} {var}: first mismatch (step, neuron) {mismatch[0]}"


def test_vectors_exercise_the_edge_cases():
    """The recorded cases really contain wraps, saturations and spikes (else the test above proves little)."""
    wrap = np.asarray(CASES["current_wrap"]["record"][0]["u"])
    assert (np.diff(np.sign(wrap[:, 0])) < 0).any() and (np.diff(np.sign(wrap[:, 1])) > 0).any()
    sat_case = CASES["voltage_saturation_inhibitory_negexp"]
    v = np.asarray(sat_case["record"][0]["v"])
    assert v.min() == -(2**23 - 1)  # negative saturation is held
    # positive saturation: v clips to 2**23 - 1, which exceeds even the largest threshold, so it spikes
    assert np.asarray(sat_case["record"][0]["s"])[:, 0].sum() >= 1
    _, rec = ChipEngine(chip_layers(sat_case)).run(sat_case["steps"])
    assert rec.saturations[0].item() > 2
    for name, case in CASES.items():
        if name != "current_wrap":  # held below threshold on purpose
            assert sum(np.sum(r["s"]) for r in case["record"]) > 0, name
    engine = ChipEngine(chip_layers(CASES["current_wrap"]))
    _, rec = engine.run(CASES["current_wrap"]["steps"], inputs=inputs_of(CASES["current_wrap"]))
    assert rec.wraps[0].item() >= 2


def test_per_neuron_decays_match_one_population_per_decay():
    """Lava shares du/dv per population; stacking the decay cases into one population with
    per-neuron du/dv (the emulator's generalisation) must reproduce every one of them."""
    decay_cases = [c for n, c in sorted(CASES.items()) if n.startswith("decay_")]
    assert len(decay_cases) >= 6
    specs = [c["layers"][0] for c in decay_cases]
    n = len(specs[0]["bias_mant"])
    w = np.concatenate([lava_weights(np.asarray(s["weights"])).T for s in specs], axis=1)
    layer = ChipLayer(
        du=np.concatenate([np.full(n, s["du"]) for s in specs]),
        dv=np.concatenate([np.full(n, s["dv"]) for s in specs]),
        vth=np.concatenate([np.full(n, s["vth"]) for s in specs]),
        weights=w, weight_exp=specs[0]["weight_exp"],
    )
    case = decay_cases[0]
    _, rec = ChipEngine([layer]).run(case["steps"], inputs=inputs_of(case), record="trace")
    for k, c in enumerate(decay_cases):
        for var in ("u", "v", "s"):
            got = rec.trace[0][var][:, 0, k * n:(k + 1) * n].numpy()
            np.testing.assert_array_equal(got, np.asarray(c["record"][0][var]), err_msg=f"{c['name']} {var}")


def test_lava_weight_preparation():
    assert lava_weights(np.array([[255.0, -3.0, 3.7, -3.7]])).tolist() == [[254, -4, 2, -4]]  # mixed: even
    assert lava_weights(np.array([[255.0, 3.0, 7.9, 0.0]])).tolist() == [[255, 3, 7, 0]]  # excitatory
    assert lava_weights(np.array([[-300.0, -3.0, -7.9]])).tolist() == [[-255, -3, -7]]  # inhibitory


@pytest.mark.slow
def test_compiled_engine_is_bit_identical():
    """ChipEngine(compile=True) fuses the LIF update with torch.compile; the integers must not change."""
    for name in ("voltage_saturation_inhibitory_negexp",):  # one case: each distinct graph costs seconds to compile
        case = CASES[name]
        _, rec = ChipEngine(chip_layers(case), compile=True).run(case["steps"], inputs=inputs_of(case), record="trace")
        for li, expected in enumerate(case["record"]):
            for var in ("u", "v", "s"):
                np.testing.assert_array_equal(rec.trace[li][var][:, 0].numpy(), np.asarray(expected[var]), err_msg=name)
