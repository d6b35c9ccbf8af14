"""Wait until the Ray cluster offers the CPUs a sweep should use, before its driver starts.

The driver keeps as many populations in flight as the cluster has CPUs (re-read as nodes join),
but it decides how far to split large populations from the CPUs it sees when it starts, and an
Optuna search fixes its trial concurrency then; a driver that starts before the workers have joined
could leave CPUs without work. This waits until the cluster reports at least
WAIT_FOR_CPUS CPUs and that number has not changed for SETTLE_S seconds (workers joining
together), or fails after WAIT_TIMEOUT_S with one line saying what it saw.

    RAY_HEAD=head:6379 WAIT_FOR_CPUS=6 python wait_for_cpus.py
"""
from __future__ import annotations

import os
import sys
import time


def main() -> int:
    want = int(os.environ.get("WAIT_FOR_CPUS", "1"))
    settle = float(os.environ.get("SETTLE_S", "10"))
    limit = float(os.environ.get("WAIT_TIMEOUT_S", "300"))
    import ray

    ray.init(address=os.environ["RAY_HEAD"], log_to_driver=False, configure_logging=False)
    try:
        start = time.monotonic()
        seen, since = -1, start
        while True:
            cpus = int(ray.cluster_resources().get("CPU", 0))
            now = time.monotonic()
            if cpus != seen:
                seen, since = cpus, now
            if cpus >= want and now - since >= settle:
                print(f"cluster ready: {cpus} CPUs", flush=True)
                return 0
            if now - start > limit:
                print(f"error: the cluster offers {cpus} CPUs after {limit:.0f} s; waiting for {want} "
                      "(WAIT_FOR_CPUS)", file=sys.stderr, flush=True)
                return 1
            time.sleep(1.0)
    finally:
        ray.shutdown()


if __name__ == "__main__":
    sys.exit(main())
