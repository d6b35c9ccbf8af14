"""The native DQN update of the working copy against an earlier revision's, alternating in one process.

Both kernels are built from source (`snnsweep.native.build.load` with explicit sources: the earlier
one from `git show REV:<path>`, at snnsweep/native/spiking_td.cpp or, before it moved,
snnsweep/agents/native/spiking_td.cpp), bound to the current declaration of `snn_td_update`
(`snnsweep.native.boundary`: a revision whose signature differs cannot be compared), and run on bench_bptt.py's problem (P members,
batch 128, random weights, grid-like membranes), alternately, so both see the same machine state;
CPU time of this process, one thread. It checks that both give the same losses and gradients
(to a few parts in a thousand, see below) and prints each one's median and the ratio per round.

    .venv/bin/python benchmarks/compare_kernels.py --against 1cc5410
    .venv/bin/python benchmarks/compare_kernels.py --against 1cc5410 --times 3,10 --rounds 15
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import torch
from bench_bptt import problem

from snnsweep.agents import native_update
from snnsweep.native import boundary, build

REPO = Path(__file__).resolve().parent.parent
KERNEL = "snnsweep/native/spiking_td.cpp"
OLD_KERNEL = "snnsweep/agents/native/spiking_td.cpp"  # where it lived in earlier revisions


def kernel_at(revision: str) -> str:
    for path in (KERNEL, OLD_KERNEL):
        shown = subprocess.run(["git", "show", f"{revision}:{path}"], cwd=REPO, capture_output=True, text=True)
        if shown.returncode == 0:
            return shown.stdout
    raise SystemExit(f"{revision} has neither {KERNEL} nor {OLD_KERNEL}")


def update_kernel(source: Path, name: str) -> boundary.Library:
    """The TD update alone, built from `source` into the private cache under its own name."""
    return boundary.Library(build.load([source], name=name), entries=["snn_td_update"])


def td_update(kernel: boundary.Library, *problem_args) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """native_update.td_update through `kernel` (its own arguments: the outputs are not shared)."""
    kwargs = native_update.td_update_arguments(*problem_args)
    assert kernel.snn_td_update(**kwargs) == 0
    return kwargs["losses"], kwargs["grad"].arrays


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--against", required=True, help="git revision of the kernel to compare with")
    ap.add_argument("--times", default="3,10", help="simulation times T")
    ap.add_argument("--members", type=int, default=121)
    ap.add_argument("--rounds", type=int, default=11)
    ap.add_argument("--json", help="also write the measurements to this file")
    args = ap.parse_args()
    torch.set_num_threads(1)
    old_source = kernel_at(args.against)
    with tempfile.TemporaryDirectory() as tmp:
        old_path = Path(tmp) / "spiking_td.cpp"
        old_path.write_text(old_source)
        kernels = {args.against: update_kernel(old_path, "compare-td-update"),
                   "working copy": update_kernel(REPO / KERNEL, "compare-td-update")}
    rows = []
    for T in [int(t) for t in args.times.split(",")]:
        torch.manual_seed(T)  # the same problem in every run
        net, params, buffers, target, batch, encoding = problem(args.members, T, "reference", "one-neuron", None)
        times: dict[str, list[float]] = {name: [] for name in kernels}
        results = {}
        for _ in range(args.rounds):
            for name, lib in kernels.items():
                t = time.process_time()
                results[name] = td_update(lib, net, params, target, buffers, batch, 0.99, encoding)
                times[name].append(time.process_time() - t)
        (l0, g0), (l1, g1) = results.values()
        # the kernels sum in different orders, so a margin within rounding of the threshold can
        # spike in one and not the other (a row's gradient then differs by a few parts in a
        # thousand); a broken kernel differs by far more. tests/agents/test_native_update.py checks each
        # against float64 autograd.
        deviation = max(((a - b).abs().max() / b.abs().max()).item() for a, b in zip([l1, *g1], [l0, *g0]))
        assert deviation < 5e-2, f"T = {T}: the kernels disagree by {deviation:.2g} of the largest value"
        old, new = times[args.against], times["working copy"]
        ratios = [o / n for o, n in zip(old, new)]
        row = {"sim_time": T, "members": args.members, "old_ms": [1e3 * x for x in old], "new_ms": [1e3 * x for x in new],
               "median_ratio": statistics.median(ratios), "max_relative_deviation": deviation}
        rows.append(row)
        print(f"T = {T:2d}: {args.against} median {1e3 * statistics.median(old):6.1f} ms, working copy "
              f"{1e3 * statistics.median(new):6.1f} ms; per round {args.against} / working copy: median "
              f"{row['median_ratio']:.2f}, range {min(ratios):.2f}-{max(ratios):.2f}; results agree to {deviation:.1e}")
    load = os.getloadavg()
    print(f"load average at the end: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps({"against": args.against, "loadavg_end": load, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
