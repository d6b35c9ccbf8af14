"""Generate bit-exact test vectors for the fixed-point emulator with Intel's Lava (lava-nc 0.10.0).

Runs ONLY inside a separate Python 3.10 environment (lava-nc 0.10.0 needs numpy < 2):

    ~/.pyenv/versions/3.10.13/bin/python -m venv .lava-venv
    .lava-venv/bin/pip install 'lava-nc==0.10.0' 'numpy<2'
    .lava-venv/bin/python tools/lava_vectors.py            # writes tests/data/lava/vectors.json

Each case is a chain  [spike source ->] Dense -> LIF -> Dense -> LIF ...  (a first LIF without a
source is driven by its bias alone, as the emulator drives its first layer), simulated with
`Loihi2SimCfg(select_tag="fixed_pt")`, i.e. Lava's `PyLifModelBitAcc` and `PyDenseModelBitAcc`.
Monitors record u, v and the spikes of every LIF at every step. The weights are written exactly as
handed to Lava (floats, Lava's (out, in) layout), so the project's engine must reproduce Lava's own
weight preparation too. The project's tests (tests/emulator/test_emulator_lava.py) replay these cases
without Lava.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parents[1] / "tests" / "data" / "lava" / "vectors.json"


def layer(n, du, dv, vth, weights=None, weight_exp=0, bias_mant=0, bias_exp=0):
    """One LIF population (n neurons) with its incoming Dense (weights [n, n_in] or None)."""
    return {
        "weights": None if weights is None else np.asarray(weights, dtype=float).tolist(),
        "weight_exp": int(weight_exp),
        "du": int(du),
        "dv": int(dv),
        "vth": int(vth),
        "bias_mant": np.broadcast_to(np.asarray(bias_mant, dtype=int), (n,)).tolist(),
        "bias_exp": np.broadcast_to(np.asarray(bias_exp, dtype=int), (n,)).tolist(),
    }


def cases() -> list[dict]:
    rng = np.random.default_rng(20261214)
    out: list[dict] = []

    # The worked check of docs/EMULATOR.md: S = 64, alpha = beta = 0.5, theta = 1.
    out.append({
        "name": "worked_check",
        "steps": 5,
        "input": np.array([[1, 0], [1, 1], [0, 0], [0, 0], [0, 0]]).T.tolist(),
        "layers": [layer(2, 2047, 2048, 64, weights=[[32, -20], [76, 4]])],
    })

    # Bias-driven first layer (how the emulator injects the weighted observation), then a mixed
    # Dense (non-integer and odd weights: Lava truncates toward zero, then floors to even), then an
    # excitatory Dense (odd weights stay) with a positive weight exponent.
    w1 = rng.uniform(-120, 255, size=(5, 6)).round(1)
    w2 = rng.integers(0, 256, size=(3, 5))
    out.append({
        "name": "bias_chain_mixed_excitatory_posexp",
        "steps": 12,
        "input": None,
        "layers": [
            layer(6, 4095, 410, 90, bias_mant=[4095, -4096, 1000, 37, -5, 2500], bias_exp=[0, 1, 3, 7, 2, 1]),
            layer(5, 2047, 2867, 300, weights=w1, weight_exp=0),
            layer(3, 0, 1, 131071, weights=w2, weight_exp=2),
        ],
    })

    # Current wrap-around both ways: 20 always-on inputs, +-254 weights << 3, no current decay.
    out.append({
        "name": "current_wrap",
        "steps": 9,
        "input": np.ones((20, 9), dtype=int).tolist(),
        "layers": [layer(2, 0, 4095, 131071, weights=[[254] * 20, [-254] * 20], weight_exp=3)],
    })

    # Voltage saturation both ways (max bias, no voltage decay; at +max v exceeds even the largest
    # threshold and spikes), then an inhibitory Dense with a negative exponent (floor shift of sums).
    out.append({
        "name": "voltage_saturation_inhibitory_negexp",
        "steps": 20,
        "input": None,
        "layers": [
            layer(3, 0, 0, 131071, bias_mant=[4095, -4096, -3000], bias_exp=7),
            layer(2, 1000, 300, 100, weights=[[-200, -3.7, -1], [-7, 0, -255]], weight_exp=-3, bias_mant=40, bias_exp=6),
        ],
    })

    # Random spike trains through mixed weights with negative exponents, two layers, with bias.
    spikes = (rng.random((10, 14)) < 0.5).astype(int)
    w1 = rng.integers(-256, 256, size=(8, 10))
    w2 = -rng.integers(0, 256, size=(4, 8))
    out.append({
        "name": "random_mixed_negexp_inhibitory",
        "steps": 14,
        "input": spikes.tolist(),
        "layers": [
            layer(8, 1000, 100, 20, weights=w1, weight_exp=-2),
            layer(4, 3000, 2000, 60, weights=w2, weight_exp=-1, bias_mant=200, bias_exp=4),
        ],
    })

    # Several decays, same input and weights: the test stacks these into one population with
    # per-neuron du/dv. du = -1 (no current decay) and dv = 4096 (full voltage decay) are the
    # ends of the mapping du = round(4096 (1 - alpha)) - 1, dv = round(4096 (1 - beta)).
    spikes = (rng.random((6, 10)) < 0.6).astype(int)
    w = rng.integers(-100, 256, size=(4, 6))
    for du, dv in [(-1, 0), (0, 4096), (409, 410), (2047, 2048), (2866, 2867), (4095, 4095), (1228, 1), (-1, 4096)]:
        out.append({
            "name": f"decay_du{du}_dv{dv}",
            "steps": 10,
            "input": spikes.tolist(),
            "layers": [layer(4, du, dv, 60, weights=w, weight_exp=1)],
        })
    return out


def run_case(case: dict) -> list[dict]:
    from lava.magma.core.run_conditions import RunSteps
    from lava.magma.core.run_configs import Loihi2SimCfg
    from lava.proc.dense.process import Dense
    from lava.proc.io.source import RingBuffer
    from lava.proc.lif.process import LIF
    from lava.proc.monitor.process import Monitor

    steps = case["steps"]
    prev_out = None
    if case["input"] is not None:
        prev_out = RingBuffer(data=np.asarray(case["input"], dtype=int)).s_out
    lifs, monitors = [], []
    for spec in case["layers"]:
        n = len(spec["bias_mant"])
        lif = LIF(shape=(n,), du=spec["du"], dv=spec["dv"], vth=spec["vth"],
                  bias_mant=np.asarray(spec["bias_mant"]), bias_exp=np.asarray(spec["bias_exp"]))
        if spec["weights"] is not None:
            dense = Dense(weights=np.asarray(spec["weights"], dtype=float), weight_exp=spec["weight_exp"])
            prev_out.connect(dense.s_in)
            dense.a_out.connect(lif.a_in)
        mons = {}
        for name, target in (("u", lif.u), ("v", lif.v), ("s", lif.s_out)):
            m = Monitor()
            m.probe(target, steps)
            mons[name] = m
        lifs.append(lif)
        monitors.append(mons)
        prev_out = lif.s_out
    lifs[0].run(condition=RunSteps(num_steps=steps), run_cfg=Loihi2SimCfg(select_tag="fixed_pt"))
    records = []
    for _lif, mons in zip(lifs, monitors):
        rec = {}
        for name, m in mons.items():
            data = next(iter(m.get_data().values()))
            values = next(iter(data.values()))
            rec[name] = np.rint(values).astype(np.int64).tolist()  # [steps, n]
        records.append(rec)
    lifs[0].stop()
    return records


def main() -> int:
    from importlib.metadata import version as pkg_version

    version = pkg_version("lava-nc")
    results = []
    for case in cases():
        case["record"] = run_case(case)
        results.append(case)
        print(f"{case['name']}: {case['steps']} steps, {len(case['layers'])} layers", file=sys.stderr)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "generator": "tools/lava_vectors.py",
        "lava_nc": version,
        "numpy": np.__version__,
        "python": sys.version.split()[0],
        "run_cfg": 'Loihi2SimCfg(select_tag="fixed_pt")',
        "layout": "weights [out, in] as given to lava Dense; record[layer][u|v|s][step][neuron], step 1 first",
        "cases": results,
    }
    OUT.write_text(json.dumps(payload, separators=(",", ":")) + "\n")
    print(f"wrote {OUT} ({OUT.stat().st_size} bytes)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
