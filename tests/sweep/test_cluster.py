"""A real two-node Ray cluster on loopback runs a `smoke` grid through `--address`.

Two `ray start` nodes on this machine, each with its own CPUs, memory, object store and temp dir,
token authentication on, all traffic on loopback:

- head: `--node-ip-address=127.0.0.1` with RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0, which stops Ray
  replacing 127.0.0.1 by the interface address (ray/_private/services.py: resolve_ip_for_localhost).
- worker: that variable cannot be set for a joining node (ray 2.61's `ray start --address` then
  aborts with "Multi-node Ray clusters are not supported"), and without it every literal
  127.0.0.1 / localhost it is given is rewritten to the interface address. So the worker takes the
  loopback address 127.0.0.2 as its node IP, and reaches the head's GCS through the IPv4-mapped
  form [::ffff:127.0.0.1], which Ray does not rewrite. Both are loopback (the kernel never sends
  127/8 off the machine), and the two nodes get distinct IPs, as two machines would.
- the driver (`snnsweep grid ... --address 127.0.0.1:<port>`) runs with the variable set, so it
  too stays on 127.0.0.1, and finds the head's raylet on this machine.

While the sweep runs, `ss -tnp` is sampled: no TCP connection of any process of the cluster or the
driver may have a non-loopback address at either end. The cluster is always torn down: every
process of the session each `ray start` created, and every descendant of those, is killed by pid
(never `ray stop`, which would stop every Ray on the machine), and the temp dirs are removed.
"""
from __future__ import annotations

import contextlib
import hashlib
import ipaddress
import json
import os
import re
import secrets
import shutil
import signal
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest

from support.grid_specs import grid_spec
from support.netutil import free_port
from support.paths import REPO

RAY = str(Path(sys.executable).with_name("ray"))
SNNSWEEP = str(Path(sys.executable).with_name("snnsweep"))
HEAD_IP, WORKER_IP = "127.0.0.1", "127.0.0.2"
NODE_MEMORY = 1_500_000_000  # Ray's logical memory per node (it would otherwise claim most of the box)
NODE_OBJECT_STORE = 150_000_000  # results are a few MB per population


def _proc_table() -> dict[int, tuple[int, int, int]]:
    """pid -> (ppid, pgid, start time in clock ticks since boot) of every live process."""
    out = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2 :].split()  # after "pid (comm) "
        out[int(entry)] = (int(fields[1]), int(fields[2]), int(fields[19]))
    return out


def _is_loopback(addr: str) -> bool:
    host = addr.rsplit(":", 1)[0].strip("[]").split("%")[0]
    if host == "*":
        return False
    ip = ipaddress.ip_address(host)
    mapped = getattr(ip, "ipv4_mapped", None)
    return (mapped or ip).is_loopback


def _off_loopback(ss_output: str, pids: set[int]) -> tuple[int, set[str]]:
    """(connections of `pids` in `ss -tnpH` output, those with a non-loopback end)."""
    seen, bad = 0, set()
    for line in ss_output.splitlines():
        if not {int(p) for p in re.findall(r"pid=(\d+)", line)} & pids:
            continue
        local, peer = line.split()[3:5]
        seen += 1
        if not (_is_loopback(local) and _is_loopback(peer)):
            bad.add(line.strip())
    return seen, bad


class LoopbackCluster:
    """`ray start` head + one joining node on loopback; `stop()` kills exactly what it started."""

    def __init__(self) -> None:
        self.port = free_port(HEAD_IP)
        self.root = Path(tempfile.mkdtemp(prefix="ray-c", dir="/tmp"))  # short: Ray's socket paths
        self.token = secrets.token_hex(32)
        # processes are known by (pid, start time), so a pid reused by someone else's process is never ours
        self.sessions: dict[int, int] = {}  # process groups of the `ray start` commands and the clients
        self.roots: dict[int, int] = {}  # plus their descendants, which Ray moves to groups of their own
        self.env = {
            **os.environ,
            "RAY_USAGE_STATS_ENABLED": "0",
            "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",
            "RAY_AUTH_MODE": "token",
            "RAY_AUTH_TOKEN": self.token,
        }
        self.env.pop("RAY_ADDRESS", None)

    @property
    def address(self) -> str:
        return f"{HEAD_IP}:{self.port}"

    def _ray_start(self, args: list[str], env: dict[str, str], name: str) -> None:
        log = self.root / f"{name}.log"
        with log.open("w") as out:
            proc = subprocess.Popen(
                [RAY, "start", *args, "--num-cpus=1", f"--memory={NODE_MEMORY}",
                 f"--object-store-memory={NODE_OBJECT_STORE}", f"--temp-dir={self.root / name}",
                 "--disable-usage-stats"],
                env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
            )
            self.adopt(proc.pid)
            try:
                rc = proc.wait(timeout=90)
            except subprocess.TimeoutExpired:
                rc = None
        table = _proc_table()
        self.roots |= {p: table[p][2] for p in self.pids() if p in table}  # the daemons it left (raylet, gcs, ...)
        if rc != 0:
            raise RuntimeError(f"ray start ({name}) failed (rc={rc}):\n{log.read_text()[-3000:]}")

    def start(self) -> None:
        self.start_head()
        self.join_worker()

    def start_head(self) -> None:
        self._ray_start(["--head", f"--node-ip-address={HEAD_IP}", f"--port={self.port}",
                         "--include-dashboard=false"], self.env, "h")

    def join_worker(self) -> None:
        worker_env = {k: v for k, v in self.env.items() if k != "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"}
        self._ray_start([f"--address=[::ffff:{HEAD_IP}]:{self.port}", f"--node-ip-address={WORKER_IP}"],
                        worker_env, "w")

    def adopt(self, pid: int) -> None:
        """Count a process this test started (the driver) as part of the cluster for ss and teardown."""
        entry = _proc_table().get(pid)  # present until reaped (we have not waited for it yet)
        if entry is not None:
            self.sessions[pid] = self.roots[pid] = entry[2]

    def launch(self, cmd: list[str], cwd: Path | None = None, **env: str) -> subprocess.Popen:
        """Start a client of the cluster (adopted, so ss watches it and teardown kills it); stderr joins stdout."""
        proc = subprocess.Popen(cmd, env={**self.env, **env}, cwd=cwd, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True, start_new_session=True)
        self.adopt(proc.pid)
        return proc

    def run(self, cmd: list[str], timeout: float, cwd: Path | None = None, **env: str) -> subprocess.CompletedProcess:
        proc = self.launch(cmd, cwd, **env)
        out, _ = proc.communicate(timeout=timeout)
        return subprocess.CompletedProcess(cmd, proc.returncode, out)

    def pids(self) -> set[int]:
        """Every live process of the cluster: its sessions' groups and all their descendants."""
        table = _proc_table()
        found = {p for p, (_, pgid, start) in table.items()
                 if (pgid in self.sessions and start >= self.sessions[pgid]) or self.roots.get(p) == start}
        grew = True
        while grew:
            more = {p for p, (ppid, _, _) in table.items() if ppid in found} - found
            found |= more
            grew = bool(more)
        return found

    def stop(self) -> None:
        for sig, wait_s in ((signal.SIGTERM, 3.0), (signal.SIGKILL, 10.0)):
            pids = self.pids()
            for pid in pids:
                try:
                    os.kill(pid, sig)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + wait_s
            while self.pids() and time.monotonic() < deadline:
                time.sleep(0.1)
        left = self.pids()
        shutil.rmtree(self.root, ignore_errors=True)
        assert not left, f"cluster processes survived teardown: {sorted(left)}"


class ConnectionWatch:
    """Samples `ss -tnp` in the background; collects connections of the cluster that leave loopback."""

    def __init__(self, cluster: LoopbackCluster, every_s: float = 0.5) -> None:
        self.cluster, self.every_s = cluster, every_s
        self.violations: set[str] = set()
        self.seen = 0  # connections of the cluster observed (the check must have looked at something)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def sample(self) -> None:
        ours = self.cluster.pids()
        out = subprocess.run(["ss", "-tnpH"], capture_output=True, text=True, check=True).stdout
        seen, bad = _off_loopback(out, ours)
        self.seen += seen
        self.violations |= bad

    def _run(self) -> None:
        while not self._stop.is_set():
            self.sample()
            self._stop.wait(self.every_s)

    def __enter__(self) -> ConnectionWatch:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.sample()


@pytest.fixture(scope="module")
def cluster():
    if shutil.which("ss") is None:
        pytest.fail("the loopback check needs `ss` (Debian/Ubuntu package iproute2)")
    c = LoopbackCluster()
    try:
        c.start()
        yield c
    finally:
        c.stop()


def test_loopback_address_check_itself():
    assert _is_loopback("127.0.0.1:6379") and _is_loopback("127.0.0.2:1") and _is_loopback("[::1]:80")
    assert _is_loopback("[::ffff:127.0.0.1]:6379")
    assert not _is_loopback("192.0.2.2:6379") and not _is_loopback("[::ffff:192.0.2.2]:1")
    assert not _is_loopback("0.0.0.0:22")  # a wildcard is not loopback
    assert not _is_loopback("*:80")


def test_connection_check_flags_a_non_loopback_peer_of_our_processes_only():
    ss = (
        'ESTAB 0 0 [::ffff:127.0.0.2]:41000 [::ffff:127.0.0.1]:6379 users:(("raylet",pid=10,fd=11))\n'
        'ESTAB 0 0 192.0.2.2:52186 192.0.2.2:46141 users:(("gcs_server",pid=11,fd=57))\n'
        'ESTAB 0 0 192.0.2.2:22 198.51.100.7:5000 users:(("sshd",pid=99,fd=3))\n'
    )
    seen, bad = _off_loopback(ss, {10, 11})
    assert seen == 2 and len(bad) == 1 and "gcs_server" in next(iter(bad))
    assert _off_loopback(ss, {10}) == (1, set())


TRIVIAL_DRIVER = """
import json, sys, time, ray
ray.init(address=sys.argv[1], log_to_driver=False)

@ray.remote(num_cpus=1)
def where(i):
    time.sleep(2.0)  # long enough that the two tasks overlap, so both 1-CPU nodes are needed
    return ray.get_runtime_context().get_node_id(), ray.util.get_node_ip_address()

print(json.dumps({"nodes": sorted(n["NodeManagerAddress"] for n in ray.nodes() if n["Alive"]),
                  "ran": ray.get([where.remote(i) for i in range(2)])}))
"""


@pytest.mark.slow
@pytest.mark.timeout(150)
def test_two_node_cluster_on_loopback_runs_tasks_on_both_nodes(cluster):
    wait_for_cpus = [sys.executable, str(REPO / "docker" / "wait_for_cpus.py")]
    with ConnectionWatch(cluster) as watch:
        ran = cluster.run([sys.executable, "-c", TRIVIAL_DRIVER, cluster.address], timeout=90)
        # the docker driver's wait for workers, on a real cluster: 2 CPUs are there, 3 never come
        ready = cluster.run(wait_for_cpus, 90, RAY_HEAD=cluster.address, WAIT_FOR_CPUS="2", SETTLE_S="0")
        short = cluster.run(wait_for_cpus, 90, RAY_HEAD=cluster.address, WAIT_FOR_CPUS="3", SETTLE_S="0",
                            WAIT_TIMEOUT_S="1")
        # token authentication is on: the same request with another token is refused
        health = [RAY, "health-check", f"--address={cluster.address}"]
        wrong = cluster.run(health, 60, RAY_AUTH_TOKEN=secrets.token_hex(32))
        right = cluster.run(health, 60)
    assert ran.returncode == 0, ran.stdout[-3000:]
    result = json.loads(ran.stdout.strip().splitlines()[-1])
    assert result["nodes"] == [HEAD_IP, WORKER_IP]
    assert {ip for _, ip in result["ran"]} == {HEAD_IP, WORKER_IP}
    assert len({node for node, _ in result["ran"]}) == 2
    assert ready.returncode == 0 and "cluster ready: 2 CPUs" in ready.stdout, ready.stdout[-2000:]
    assert short.returncode == 1 and "offers 2 CPUs" in short.stdout, short.stdout[-2000:]
    assert wrong.returncode != 0 and "InvalidAuthToken" in wrong.stdout, wrong.stdout[-2000:]
    assert right.returncode == 0, right.stdout[-2000:]
    assert watch.seen > 0
    assert not watch.violations, "connections left loopback:\n" + "\n".join(sorted(watch.violations))


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_smoke_grid_through_address_trains_on_both_nodes_and_lands_every_result(cluster, tmp_path):
    from snnsweep.spec import find_spec, load_spec
    from snnsweep.sweep.grid import expand

    spec = load_spec(find_spec("cartpole", "grid"), preset="smoke")
    plans = expand(spec)
    shapes = {p.shape for p in plans}
    assert len(shapes) >= 2, "the smoke grid needs two populations to occupy both nodes"
    db = tmp_path / "x.db"
    cmd = [SNNSWEEP, "grid", "cartpole", "--preset", "smoke", "--address", cluster.address, "--db", f"sqlite:///{db}"]
    with ConnectionWatch(cluster) as watch:
        proc = cluster.run(cmd, timeout=200, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout[-4000:]
    assert watch.seen > 0
    assert not watch.violations, "connections left loopback:\n" + "\n".join(sorted(watch.violations))

    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    con.row_factory = sqlite3.Row
    (sweep,) = con.execute("SELECT * FROM snn_sweeps").fetchall()
    assert sweep["status"] == "completed" and sweep["n_trials"] == len(plans)
    rows = con.execute("SELECT * FROM snn_trials WHERE sweep_id = ? ORDER BY id", (sweep["id"],)).fetchall()
    con.close()
    # every trial of the spec has exactly one row, and every one finished with its full result
    assert sorted((r["alpha"], r["threshold"], r["encoding"]) for r in rows) == sorted(
        (p.alpha, p.threshold, p.encoding) for p in plans)
    episodes = spec.agent["episodes"]
    for r in rows:
        assert r["status"] == "completed" and r["error"] is None, dict(r)
        curve = json.loads(r["returns"])
        assert len(curve) == episodes and all(1 <= x <= 200 for x in curve)  # CartPole-v0 returns
        rates = json.loads(r["firing_rates"])
        assert len(rates) == 2 and all(0.0 <= x <= 1.0 for x in rates)
        assert r["wall_time_s"] > 0 and r["env_steps"] == sum(curve)
        # the checkpoint travelled back to the driver, which wrote it under its own storage/
        ckpt = Path(r["checkpoint_path"])
        ckpt = ckpt if ckpt.is_absolute() else tmp_path / ckpt
        assert ckpt.is_relative_to(tmp_path) and hashlib.sha256(ckpt.read_bytes()).hexdigest() == r["checkpoint_sha256"]
    # both nodes trained: two 1-CPU nodes, two populations in flight at once, one on each
    node_of = {r["id"]: r["host"].rsplit("/", 1)[-1] for r in rows}
    assert set(node_of.values()) == {HEAD_IP, WORKER_IP}, {r["host"] for r in rows}


# 8 one-trial populations of a second or more each, so the head cannot train all of them before the
# late node joins (at 60 episodes a trial took 0.2 s with the native step: 1 run in 10 did)
ELASTIC_SPEC = grid_spec("elastic", [0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0], episodes=400)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_node_that_joins_during_a_sweep_gets_work(tmp_path):
    """The driver starts on a one-CPU head (one population in flight); a node joins while the first
    population trains, and the driver's in-flight limit grows with the cluster: the new node trains some
    of the remaining populations. With the limit fixed at start, every trial would run on the head."""
    late = LoopbackCluster()
    try:
        late.start_head()
        spec = tmp_path / "elastic.toml"
        spec.write_text(ELASTIC_SPEC)
        db = tmp_path / "e.db"
        with ConnectionWatch(late) as watch:
            proc = late.launch([SNNSWEEP, "grid", str(spec), "--address", late.address, "--db", f"sqlite:///{db}"],
                               cwd=tmp_path)
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline and proc.poll() is None:  # the first population is in flight
                try:
                    with contextlib.closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5)) as con:
                        if con.execute("SELECT count(*) FROM snn_trials WHERE status = 'running'").fetchone()[0]:
                            break
                except sqlite3.Error:
                    pass
                time.sleep(0.2)
            assert proc.poll() is None, proc.communicate()[0][-3000:]
            late.join_worker()
            out, _ = proc.communicate(timeout=240)
        assert proc.returncode == 0, out[-4000:]
        assert not watch.violations, "connections left loopback:\n" + "\n".join(sorted(watch.violations))
        with contextlib.closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True)) as con:
            rows = con.execute("SELECT status, host FROM snn_trials").fetchall()
        assert len(rows) == 8 and all(status == "completed" for status, _ in rows), rows
        hosts = [host.rsplit("/", 1)[-1] for _, host in rows]
        assert hosts.count(WORKER_IP) >= 1 and hosts.count(HEAD_IP) >= 1, hosts
    finally:
        late.stop()
