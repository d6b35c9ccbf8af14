"""Executors: where populations train. `ray` (default; embedded local instance or a cluster) or `inline`.

Both offer the same small interface to the driver: `submit(pop)`, `wait(timeout)` -> finished
(population, outcomes | exception) pairs, `progress()` -> fraction done per running population,
`cancel()` and `shutdown()`.

The embedded Ray instance follows the project's rules: usage stats off, loopback only
(RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 stops Ray replacing 127.0.0.1 with the interface address),
explicit num_cpus, memory and object store, and a temp dir of its own, removed at shutdown.
A population whose worker process dies is retried by Ray (max_retries); an exception raised by
training is not retried (it would fail the same way) and fails the population's members.
"""
from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

from snnsweep.errors import UserError, echo
from snnsweep.sweep import reaper
from snnsweep.sweep.interrupts import ctrl_c_deferred
from snnsweep.sweep.populations import Population
from snnsweep.sweep.worker import WorkerOutcome, run_population

MAX_RETRIES = 3  # a population whose worker dies (OOM kill, SIGKILL, node loss) is retried this often
OBJECT_STORE_BYTES = 256 * 2**20  # results are a few MB per population (checkpoints, curves)
MEMORY_PER_WORKER = 2 * 2**30
PROGRESS_EVERY_S = 1.0
SLOTS_EVERY_S = 5.0  # how often a driver on a cluster re-reads its CPU count (nodes join and leave)
CONNECT_TIMEOUT_S = 5.0  # a cluster address must answer (TCP, then the GCS) within this, or is refused
SESSION_ENV = reaper.MARK_ENV  # marks the embedded instance's processes for the watchdog

Finished = tuple[Population, "list[WorkerOutcome] | BaseException"]


class Executor(Protocol):
    slots: int  # populations in flight at once (may change between reads: a cluster grows)
    local: bool  # training runs on this machine (it can read and write the driver's storage folder)

    def submit(self, pop: Population) -> None: ...
    def wait(self, timeout: float) -> list[Finished]: ...
    def progress(self) -> dict[str, float]: ...
    def cancel(self) -> None: ...
    def shutdown(self) -> None: ...


class InlineExecutor:
    """Trains each population in this process when the driver waits for it (debugging, tests)."""

    def __init__(self, device: str | None = None) -> None:
        self.slots = 1
        self.local = True
        self.device = device
        self.queue: list[Population] = []
        self.current: dict[str, float] = {}
        self.on_progress: Callable[[], None] | None = None  # the driver's progress report
        self.last_report = 0.0

    def submit(self, pop: Population) -> None:
        self.queue.append(pop)

    def wait(self, timeout: float) -> list[Finished]:
        if not self.queue:
            return []
        pop = self.queue.pop(0)

        def progress(done: int, total: int) -> None:
            self.current[pop.label] = done / max(total, 1)
            if self.on_progress is not None and time.monotonic() - self.last_report >= PROGRESS_EVERY_S:
                self.last_report = time.monotonic()
                self.on_progress()

        try:
            out: list[WorkerOutcome] | BaseException = run_population(pop, threads=os.cpu_count() or 1,
                                                                       progress=progress, device=self.device)
        except Exception as exc:
            out = exc
        self.current.pop(pop.label, None)
        return [(pop, out)]

    def progress(self) -> dict[str, float]:
        return dict(self.current)

    def cancel(self) -> None:
        self.queue.clear()

    def shutdown(self) -> None:
        self.queue.clear()


WORKER_NICENESS_ENV = "RAY_worker_niceness"  # read by the raylet when it starts a worker


def _loopback_only() -> None:
    """Keep the embedded instance on 127.0.0.1: without this Ray swaps 127.0.0.1 for the interface address.

    Ray reads the variable when it is first imported (and its processes read it at start), so set it
    before the import, and correct the constant when Ray was imported earlier in this process.
    """
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    constants = sys.modules.get("ray._private.ray_constants")
    if constants is not None:
        constants.ENABLE_RAY_CLUSTER = False


def _is_loopback(address: str) -> bool:
    host = address.split("://", 1)[-1].rsplit(":", 1)[0].strip("[]")
    return host in ("127.0.0.1", "localhost", "::1")


def _host_port(address: str) -> tuple[str, int]:
    """HOST:PORT (or [IPv6]:PORT), the form of a Ray head's GCS address; anything else is one line."""
    host, sep, port = address.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65_535 or any(c.isspace() for c in host):
        raise UserError(f"invalid Ray cluster address {echo(address)}: expected HOST:PORT of the head's GCS, "
                        "e.g. 10.0.0.5:6379 (or ray://HOST:PORT with the Ray Client extra)")
    return host, int(port)


# Run in a child process: the GCS client blocks in C++ with its own endless retries, so the parent bounds it
# by a clock that starts after the (slow) import, and by killing the child.
_GCS_PROBE = """
import os, sys, threading
from ray._raylet import GcsClient
threading.Timer(float(sys.argv[2]), lambda: os._exit(3)).start()
try:
    GcsClient(address=sys.argv[1]).cluster_id
except Exception as exc:
    print(f"{type(exc).__name__}: {exc}".splitlines()[0], file=sys.stderr)
    os._exit(4)
os._exit(0)
"""
_answered: set[str] = set()  # addresses that answered in this process (the CLI checks before the executor)


def check_address(address: str) -> str:
    """Refuse, within CONNECT_TIMEOUT_S and before anything is written, a cluster address that is malformed or
    where no Ray head answers; the address to pass to ray.init.

    Without this, ray.init on an address where nothing listens retries "Failed to connect to GCS" for ten
    minutes and more. HOST:PORT gets a TCP connect, then a GCS handshake (Ray's own client, in a child process
    killed at the timeout); ray:// needs the Ray Client extra and gets the TCP connect.
    """
    address = address.strip()
    where = f"cannot join the Ray cluster at {echo(address)}"
    if address in _answered:
        return address
    if address in ("auto", "local"):
        raise UserError(f"{where}: give the head's HOST:PORT (without --address or RAY_ADDRESS, snnsweep starts "
                        "its own local Ray instance)")
    client = address.startswith("ray://")
    if client:
        from ray._private.utils import get_ray_client_dependency_error  # Ray on first use (see RayExecutor)

        if get_ray_client_dependency_error() is not None:
            raise UserError(f"{where}: Ray Client requires pip package `ray[client]` (not installed); give the head's "
                            "GCS address HOST:PORT instead")
    host, port = _host_port(address.removeprefix("ray://"))
    try:
        socket.create_connection((host, port), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as exc:
        why = "nothing answered" if isinstance(exc, TimeoutError) else (exc.strerror or str(exc)).lower()
        raise UserError(f"{where}: {why} (connect timeout {CONNECT_TIMEOUT_S:g} s)") from None
    if not client:
        env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
        if _is_loopback(address):
            env["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
        probe = subprocess.run([sys.executable, "-c", _GCS_PROBE, address, str(CONNECT_TIMEOUT_S)], env=env,
                               capture_output=True, text=True, timeout=CONNECT_TIMEOUT_S + 120)
        if probe.returncode == 3:
            raise UserError(f"{where}: something listens there, but no Ray GCS answered within {CONNECT_TIMEOUT_S:g} s "
                            "(connect timeout); is it the head's GCS port (ray start --head --port)?")
        if probe.returncode != 0:
            lines = probe.stderr.strip().splitlines()
            raise UserError(f"{where}: {lines[-1] if lines else f'the GCS check failed (exit {probe.returncode})'}")
    _answered.add(address)
    return address


def check_device(device: str | None, local: bool) -> None:
    """Refuse a --device torch does not know, or (training here, not on a cluster) one this machine lacks:
    otherwise every trial would start, fail and be recorded as failed."""
    if device is None:
        return
    import torch  # on first use: the driver of a CPU sweep never loads it

    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        dev = None
    if dev is None or dev.type not in ("cpu", "cuda"):
        raise UserError(f"unknown --device {echo(device)}: expected cpu, cuda or cuda:N")
    if dev.type == "cuda" and local:
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise UserError(f"--device {echo(device)}: this machine has no CUDA device (torch.cuda.is_available() is "
                            "False); train on cpu, or on a cluster with GPUs via --address")
        if dev.index is not None and dev.index >= count:
            raise UserError(f"--device {echo(device)}: this machine has {count} CUDA device(s), cuda:0 to cuda:{count - 1}")


UNTIL_RAY_SETTLES = "stopping once Ray has started or stopped"  # what a Ctrl-C during ray.init/shutdown waits for


def _memory_bytes() -> int:
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


class RayExecutor:
    """Populations as Ray tasks, on an embedded local instance (address None) or an existing cluster."""

    def __init__(self, address: str | None = None, workers: int | None = None, device: str | None = None) -> None:
        os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
        address = address or os.environ.get("RAY_ADDRESS") or None
        if address is None or _is_loopback(address):
            _loopback_only()
        import ray  # here, after _loopback_only: the inline executor and the commands that check a spec never import it

        self.ray = ray
        self.local = address is None  # the embedded instance; a cluster's workers may be on other machines
        self.temp_dir: str | None = None
        self.watchdog = None
        if ray.is_initialized():
            ray.shutdown()
        # ray.init installs the core worker's own SIGTERM handler in the driver, which aborts the process
        # (exit 134, no resume hint); the command's handler (SIGTERM = Ctrl-C) is put back after it
        sigterm = signal.getsignal(signal.SIGTERM)
        if address is None:
            workers = workers or os.cpu_count() or 1
            # short path (Ray's socket paths must fit 107 bytes); tests point SNNSWEEP_RAY_TMPDIR at their own
            self.temp_dir = tempfile.mkdtemp(prefix="snnsweep-ray-", dir=os.environ.get("SNNSWEEP_RAY_TMPDIR", "/tmp"))
            memory = min(workers * MEMORY_PER_WORKER, int(_memory_bytes() * 0.6))
            # every process Ray starts inherits this mark, so the watchdog finds even those that left the
            # driver's process tree (an agent whose raylet died before the watchdog's next look)
            os.environ[SESSION_ENV] = self.temp_dir
            # Ray starts its workers at nice 15; on a machine doing anything else the sweep's own training
            # then gets the least CPU of all. Our workers ARE the job: run them at the driver's priority.
            os.environ.setdefault(WORKER_NICENESS_ENV, "0")
            self.watchdog = reaper.start(session_dir=self.temp_dir)  # Ray's processes die with the driver, even a SIGKILLed one
            try:
                with ctrl_c_deferred(UNTIL_RAY_SETTLES):
                    ray.init(
                        num_cpus=workers, _memory=memory, object_store_memory=OBJECT_STORE_BYTES,
                        _temp_dir=self.temp_dir, _node_ip_address="127.0.0.1", include_dashboard=False,
                        log_to_driver=False, configure_logging=False,
                    )
            except (ConnectionError, RuntimeError, ValueError, OSError) as exc:
                self.shutdown()
                raise UserError(f"cannot start the local Ray instance: {str(exc).splitlines()[0]}") from None
            except KeyboardInterrupt:  # Ctrl-C while Ray starts: stop what it started before the driver goes
                self.shutdown()
                raise
        else:
            address = check_address(address)  # bounded: ray.init alone waits for ever on an address that never answers
            try:
                with ctrl_c_deferred(UNTIL_RAY_SETTLES):
                    ray.init(address=address, log_to_driver=False, configure_logging=False)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                raise UserError(f"cannot join the Ray cluster at {address}: {str(exc).splitlines()[0]}") from None
            except KeyboardInterrupt:  # Ctrl-C while joining: leave the cluster before the driver goes
                self.shutdown()
                raise
        if callable(sigterm):
            signal.signal(signal.SIGTERM, sigterm)
        # on a cluster without --workers, the in-flight limit follows the cluster's CPUs as nodes join
        self.elastic = address is not None and not workers
        self._slots_read_at = time.monotonic()
        self._slots = max(1, workers or self._cluster_cpus(1))
        self.board = _ProgressBoard.options(num_cpus=0).remote()
        # Ray hides GPUs from tasks that do not ask for one: with a CUDA device, each task takes a share
        gpus = 1.0 / self.slots if device and str(device).startswith("cuda") else 0
        self.remote = ray.remote(num_cpus=1, num_gpus=gpus, max_retries=MAX_RETRIES, retry_exceptions=False)(
            _ray_population)
        self.refs: dict[Any, Population] = {}
        self.device = device

    def _cluster_cpus(self, fallback: int) -> int:
        try:
            return int(self.ray.cluster_resources().get("CPU", 1))
        except Exception:  # the GCS is briefly unreachable: keep the last count
            return fallback

    @property
    def slots(self) -> int:
        if self.elastic and time.monotonic() - self._slots_read_at > SLOTS_EVERY_S:
            self._slots_read_at = time.monotonic()
            self._slots = max(1, self._cluster_cpus(self._slots))
        return self._slots

    def submit(self, pop: Population) -> None:
        self.refs[self.remote.remote(pop, self.board, self.device)] = pop

    def wait(self, timeout: float) -> list[Finished]:
        if not self.refs:
            return []
        ready, _ = self.ray.wait(list(self.refs), num_returns=1, timeout=timeout)
        out: list[Finished] = []
        for ref in ready:
            pop = self.refs.pop(ref)
            try:
                out.append((pop, self.ray.get(ref)))
            except Exception as exc:  # RayTaskError (training raised), WorkerCrashedError after retries, ...
                out.append((pop, exc))
        return out

    def progress(self) -> dict[str, float]:
        try:
            return self.ray.get(self.board.snapshot.remote(), timeout=5)
        except Exception:
            return {}

    def cancel(self) -> None:
        # No ray.cancel: cancelling a task whose reply is already on its way aborts Ray 2.61's driver
        # ("Tried to complete task that was not pending"; seen in this suite with force=True and with
        # force=False). The tasks end with the job instead: shutdown() stops the embedded instance and
        # its workers, and on a cluster the raylets kill a job's workers when its driver disconnects.
        self.refs.clear()

    def shutdown(self) -> None:
        try:
            with ctrl_c_deferred(UNTIL_RAY_SETTLES):
                self.ray.shutdown()
        finally:
            if self.watchdog is not None:
                reaper.stop(self.watchdog)
                self.watchdog = None
            if self.temp_dir is not None:
                shutil.rmtree(self.temp_dir, ignore_errors=True)
                if os.environ.get(SESSION_ENV) == self.temp_dir:
                    del os.environ[SESSION_ENV]


def _ray_population(pop: Population, board: Any, device: str | None) -> list[WorkerOutcome]:
    """The Ray task: one CPU, one torch thread; progress goes to the board at most once a second."""
    last = [0.0]
    lock = threading.Lock()

    def progress(done: int, total: int) -> None:
        now = time.monotonic()
        with lock:
            if now - last[0] < PROGRESS_EVERY_S and done < total:
                return
            last[0] = now
        board.report.remote(pop.label, done / max(total, 1))

    try:
        return run_population(pop, threads=1, progress=progress, device=device)
    finally:
        board.forget.remote(pop.label)


class _ProgressBoardImpl:
    def __init__(self) -> None:
        self.fractions: dict[str, float] = {}

    def report(self, label: str, fraction: float) -> None:
        self.fractions[label] = fraction

    def forget(self, label: str) -> None:
        self.fractions.pop(label, None)

    def snapshot(self) -> dict[str, float]:
        return dict(self.fractions)


class _LazyActor:
    """Create the Ray actor class on first use, so importing this module does not import Ray."""

    def options(self, **kw: Any) -> Any:
        import ray

        return ray.remote(_ProgressBoardImpl).options(**kw)


_ProgressBoard = _LazyActor()


def make_executor(kind: str, address: str | None, workers: int | None, device: str | None = None) -> Executor:
    if kind == "inline":
        return InlineExecutor(device)
    if kind == "ray":
        return RayExecutor(address, workers, device)
    raise UserError(f"unknown executor {kind!r}; expected ray or inline")
