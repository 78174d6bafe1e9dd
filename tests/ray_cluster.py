"""A throwaway multi-node Ray cluster on the loopback address, for the fault tests.

Every node is a ``ray start`` on 127.0.0.1 with ports picked free and its own ``--temp-dir``;
the processes Ray spawns (GCS, raylets, agents, workers) are found by that temp dir in their
command lines, so :meth:`LocalCluster.stop` kills exactly them (never ``ray stop``, which stops
every Ray of the user) and can check that none outlives the test.
"""
from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def free_ports(n: int) -> list[int]:
    """``n`` distinct TCP ports free on 127.0.0.1 now."""
    socks, ports = [], []
    try:
        while len(ports) < n:
            s = socket.socket()
            s.bind(("127.0.0.1", 0))
            socks.append(s)
            ports.append(s.getsockname()[1])
    finally:
        for s in socks:
            s.close()
    return ports


def free_port_range(width: int, tries: int = 50) -> tuple[int, int]:
    """A run of ``width`` consecutive ports free on 127.0.0.1 (for Ray's worker ports)."""
    import random

    for _ in range(tries):
        lo = random.randint(20000, 60000 - width)
        socks = []
        try:
            for p in range(lo, lo + width):
                s = socket.socket()
                socks.append(s)
                s.bind(("127.0.0.1", p))
            return lo, lo + width - 1
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free port range")


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _uses(pid: int, root: str) -> bool:
    """Whether the process has ``root`` in its command line or environment (``STOMAX_TEST_RAY``),
    or a file under it open (Ray's processes log into their session directory; workers and
    agents rename themselves, which can overwrite what /proc shows of both)."""
    if root in _cmdline(pid):
        return True
    try:
        if root.encode() in Path(f"/proc/{pid}/environ").read_bytes():
            return True
    except OSError:
        pass
    try:
        fds = os.listdir(f"/proc/{pid}/fd")
    except OSError:
        return False
    for fd in fds:
        try:
            if os.readlink(f"/proc/{pid}/fd/{fd}").startswith(root):
                return True
        except OSError:
            continue
    return False


def pids_using(root: str, *needles: str) -> list[int]:
    """Live processes (not zombies) that use ``root`` (see :func:`_uses`) and whose command
    line contains every needle."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        pid = int(d.name)
        try:
            state = (d / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except (OSError, IndexError):
            continue
        if state != "Z" and _uses(pid, root) and all(n in _cmdline(pid) for n in needles):
            out.append(pid)
    return out


class LocalCluster:
    """``head`` plus ``ray start --address`` nodes, all on 127.0.0.1, each with its own
    temp dir (so their processes can be told apart)."""

    def __init__(self, env: dict | None = None, object_store_mb: int = 80):
        self.env = dict(env or os.environ)
        self.env.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        self.mb = object_store_mb
        self.dirs: dict[str, str] = {}
        self.address: str | None = None
        self.gcs_port: int | None = None

    def _start(self, name: str, cpus: int, head: bool) -> None:
        # short (Ray's socket paths); ROOT/ray is where a driver with RAY_TMPDIR=ROOT looks for
        # the cluster running on this machine
        root = tempfile.mkdtemp(prefix=f"stxray-{name}-", dir="/tmp")
        self.dirs[name] = root
        tmp = os.path.join(root, "ray")
        p = free_ports(8)
        lo, hi = free_port_range(12)
        args = ["ray", "start", "--node-ip-address", "127.0.0.1", "--num-cpus", str(cpus),
                "--num-gpus", "0", "--temp-dir", tmp, "--object-store-memory", str(self.mb * 2**20),
                "--node-manager-port", str(p[0]), "--object-manager-port", str(p[1]),
                "--dashboard-agent-listen-port", str(p[2]), "--dashboard-agent-grpc-port", str(p[3]),
                "--metrics-export-port", str(p[4]), "--runtime-env-agent-port", str(p[5]),
                "--min-worker-port", str(lo), "--max-worker-port", str(hi), "--disable-usage-stats"]
        if head:
            self.gcs_port = p[6]
            self.address = f"127.0.0.1:{p[6]}"
            args += ["--head", "--port", str(p[6]), "--include-dashboard", "false",
                     "--dashboard-host", "127.0.0.1"]
        else:
            args += ["--address", self.address]
        env = dict(self.env, STOMAX_TEST_RAY=root)
        res = subprocess.run(args, env=env, capture_output=True, text=True, timeout=120)
        if res.returncode != 0:
            raise RuntimeError(f"ray start ({name}) failed: {res.stdout[-2000:]}{res.stderr[-2000:]}")

    def start_head(self, cpus: int = 1) -> "LocalCluster":
        self._start("head", cpus, head=True)
        return self

    def add_node(self, name: str, cpus: int = 1) -> None:
        self._start(name, cpus, head=False)

    def pids(self, name: str | None = None, *needles: str) -> list[int]:
        names = [name] if name else list(self.dirs)
        return sorted({pid for n in names for pid in pids_using(self.dirs[n], *needles)})

    def kill(self, name: str, *needles: str, sig: int = signal.SIGKILL, spare: tuple = ()) -> list[int]:
        """Send ``sig`` to the node's processes (those whose command line holds every needle),
        except the pids in ``spare`` (a driver has files of the head's session open too)."""
        pids = [p for p in self.pids(name, *needles) if p not in spare]
        for pid in pids:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        return pids

    def stop(self, timeout: float = 20.0) -> list[int]:
        """Kill every process of every node; returns those still alive after ``timeout``."""
        deadline = time.monotonic() + timeout
        left = self.pids()
        while left and time.monotonic() < deadline:
            for name in self.dirs:
                self.kill(name)
            time.sleep(0.3)
            left = self.pids()
        for d in self.dirs.values():
            shutil.rmtree(d, ignore_errors=True)
        return left


def ray_available() -> str | None:
    """Why the fault tests cannot run here (None when they can)."""
    try:
        import ray  # noqa: F401
    except ImportError:
        return "ray is not installed (pip install 'stomax[ray]'); the Ray fault tests need it"
    if shutil.which("ray") is None:
        return "the `ray` command is not on PATH; the Ray fault tests start nodes with it"
    if not sys.platform.startswith("linux"):
        return "the Ray fault tests find Ray's processes through /proc (Linux only)"
    return None
