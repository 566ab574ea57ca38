"""A Ray cluster of separate ``ray start`` nodes on this machine, joined by address (the multi-node
test, ``exaug scale --local-cluster``).

:class:`LocalCluster` starts a head (``ray start --head --block``) and ``nodes - 1`` more nodes
(``ray start --address HEAD:PORT --block``), each its own process with ``--num-cpus`` CPUs, so that
tasks that ask for one CPU each must spread over the nodes, exactly as on machines joined by
address.  The head takes this machine's address (Ray's own choice for a head; the driver, which
joins at ``127.0.0.1:PORT``, attaches to its raylet), node ``i`` >= 1 the loopback address
127.0.0.(i+1) (Linux routes all of 127/8 to this machine), so that a task can tell which node it
runs on.  Every port is one the OS hands out free
(no fixed default port of Ray's, so two clusters on one machine do not collide), the session folder
is a fresh short temporary folder (a Unix socket's path holds at most 107 bytes).

Each node is started in a session of its own (``setsid``); :meth:`LocalCluster.stop` sends SIGTERM
to each ``ray start`` process (which stops what it started), then SIGKILL to any process still in
one of those sessions, by its id: never ``ray stop``, which ends every Ray on the machine.  Use it as
a context manager; it stops on any error, a failing test included.
"""

from __future__ import annotations

import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def free_port() -> int:
    """A TCP port that is free on every address of this machine now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("", 0))
        return s.getsockname()[1]


def free_port_range(n: int, tries: int = 200) -> tuple[int, int]:
    """``n`` consecutive free ports (Ray's worker ports), as (first, last)."""
    rng = random.Random(os.getpid() ^ time.monotonic_ns())
    for _ in range(tries):
        first = rng.randrange(20000, 60000 - n)
        socks = []
        try:
            for p in range(first, first + n):
                s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                socks.append(s)
                s.bind(("", p))
            return first, first + n - 1
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError(f"no {n} consecutive free ports found")


def _ray_cli() -> str:
    ray = Path(sys.executable).with_name("ray")
    return str(ray) if ray.exists() else (shutil.which("ray") or "ray")


def _session_pids(sid: int) -> list[int]:
    """The processes of session ``sid`` (Linux /proc; empty elsewhere)."""
    out = []
    for d in Path("/proc").glob("[0-9]*"):
        try:
            fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[3]) == sid:  # after the name: state, ppid, pgrp, session
            out.append(int(d.name))
    return out


def _process_name(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return ""


class LocalCluster:
    """``nodes`` Ray nodes of ``cpus`` CPUs each on this machine, joined by address (module docstring).

    ``address``: the head's ``127.0.0.1:PORT``, what ``exaug run --executor ray --address`` takes;
    ``commands``: the ``ray start`` command line of each node, as run.
    """

    def __init__(self, nodes: int = 2, cpus: int = 1, object_store_bytes: int = 80 * 2 ** 20,
                 start_timeout_s: float = 180.0):
        if nodes < 1:
            raise ValueError("a cluster has at least one node")
        self.n, self.cpus, self.store_bytes, self.timeout = int(nodes), int(cpus), int(object_store_bytes), start_timeout_s
        self.procs: list[subprocess.Popen] = []
        self.logs: list[Path] = []
        self.commands: list[list[str]] = []
        self.temp = Path(tempfile.mkdtemp(prefix="exr-", dir="/tmp" if Path("/tmp").is_dir() else None))
        self.port = free_port()
        self.address = f"127.0.0.1:{self.port}"

    # --- lifecycle ------------------------------------------------------------

    def __enter__(self) -> "LocalCluster":
        try:
            self.start()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def node_ip(self, i: int) -> str | None:
        """Node ``i``'s address: None for the head (Ray's choice: this machine's), else 127.0.0.(i+1)."""
        return None if i == 0 else f"127.0.0.{i + 1}"

    def _command(self, i: int) -> list[str]:
        lo, hi = free_port_range(24)
        node_ip = self.node_ip(i)
        ip = ["--node-ip-address", node_ip] if node_ip else []
        cmd = [_ray_cli(), "start", "--block", *ip, "--num-cpus", str(self.cpus),
               "--num-gpus", "0", "--object-store-memory", str(self.store_bytes), "--disable-usage-stats",
               "--node-manager-port", str(free_port()), "--object-manager-port", str(free_port()),
               "--min-worker-port", str(lo), "--max-worker-port", str(hi),
               "--dashboard-agent-listen-port", str(free_port()), "--dashboard-agent-grpc-port", str(free_port()),
               "--runtime-env-agent-port", str(free_port()), "--metrics-export-port", str(free_port())]
        if i == 0:
            cmd[2:2] = ["--head", "--port", str(self.port), "--include-dashboard", "false",
                        "--dashboard-port", str(free_port()),
                        "--temp-dir", str(self.temp)]
        else:
            cmd[2:2] = ["--address", self.address]
        return cmd

    def start(self) -> None:
        """Start the head, wait for it, then the other nodes, and wait until all of them are alive."""
        env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0")
        for i in range(self.n):
            cmd = self._command(i)
            log = self.temp / f"node-{i}.log"
            with open(log, "wb") as fh:
                self.procs.append(subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env,
                                                   start_new_session=True))
            self.logs.append(log)
            self.commands.append(cmd)
            self.wait_nodes(i + 1)

    def alive_nodes(self) -> int | None:
        """How many nodes the head's GCS counts alive (``ray status``), None while it does not answer."""
        res = subprocess.run([_ray_cli(), "status", "--address", self.address], capture_output=True, text=True,
                             timeout=60)
        if res.returncode != 0:
            return None
        text = res.stdout.split("Pending:")[0]
        return sum(1 for line in text.splitlines() if line.strip().startswith("1 node_"))

    def wait_nodes(self, n: int) -> None:
        t0 = time.monotonic()
        while True:
            for p, log in zip(self.procs, self.logs):
                if p.poll() is not None:
                    raise RuntimeError(f"ray start exited ({p.returncode}): {log.read_text()[-2000:]}")
            try:
                if (self.alive_nodes() or 0) >= n:
                    return
            except subprocess.TimeoutExpired:
                pass
            if time.monotonic() - t0 > self.timeout:
                raise RuntimeError(f"{n} Ray node(s) not alive after {self.timeout:.0f} s; logs in {self.temp}")
            time.sleep(1.0)

    def pids(self, i: int) -> list[int]:
        """The processes of node ``i`` (its ``ray start``'s session)."""
        return _session_pids(self.procs[i].pid)

    def raylet_pid(self, i: int) -> int:
        pids = [p for p in self.pids(i) if _process_name(p) == "raylet"]
        if len(pids) != 1:
            raise RuntimeError(f"node {i}: expected one raylet, found {pids}")
        return pids[0]

    def kill_raylet(self, i: int) -> int:
        """SIGKILL node ``i``'s raylet (a node lost: its workers end with it); returns its pid."""
        pid = self.raylet_pid(i)
        os.kill(pid, signal.SIGKILL)
        return pid

    def stop(self) -> None:
        """Stop every node: SIGTERM to its ``ray start``, then SIGKILL to what is left of its session."""
        for p in self.procs:
            if p.poll() is None:
                try:
                    os.kill(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + 20
        for p in self.procs:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        for p in self.procs:
            for _ in range(50):
                left = [q for q in _session_pids(p.pid) if q != os.getpid()]
                if not left:
                    break
                for q in left:
                    try:
                        os.kill(q, signal.SIGKILL)
                    except ProcessLookupError:
                        pass
                time.sleep(0.1)
            if p.poll() is None:
                p.wait(timeout=10)
        shutil.rmtree(self.temp, ignore_errors=True)


__all__ = ["LocalCluster", "free_port", "free_port_range"]
