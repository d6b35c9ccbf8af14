"""Run every benchmarks/bench_*.py in turn (`make bench`); exit non-zero if any of them failed.

Each benchmark prints its own numbers; record them in docs/BENCHMARKS.md with the machine and command.
Arguments after `--` are not forwarded: every benchmark runs with its own defaults.
"""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path


def main() -> int:
    here = Path(__file__).resolve().parent
    failed = []
    for script in sorted(here.glob("bench_*.py")):
        print(f"== {script.name}", flush=True)
        t = time.perf_counter()
        code = subprocess.call([sys.executable, str(script)], cwd=here.parent)
        print(f"== {script.name}: exit {code} after {time.perf_counter() - t:.0f} s", flush=True)
        if code:
            failed.append(script.name)
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
