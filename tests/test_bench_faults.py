"""Faults and bad inputs of ``stomax bench`` that end in one line, not a traceback or a silent
number: Ray failing under a run (a stand-in for the ``ray`` module decides when; the real
cluster is in test_bench_ray_cluster.py), a shard or input file damaged inside its .npz, and a
model benched against another dataset than its own."""
from __future__ import annotations

import json
import sys
import types
import zipfile
from pathlib import Path

import numpy as np
import pytest

from _hardening import unregister_bench_plugins  # noqa: F401
from _hardening import FAKE, assert_ok, assert_refused, run
from stomax import _io

BENCH = ("bench", "--plugin", FAKE, "--model", "benchfake", "--no-progress", "--no-data-row",
         "--samplers", "default", "--n-samples", 12, "--shard-size", 3)


# ------------------------------------------------------------------ Ray failing under a run

class FakeRay:
    """Just enough of the ``ray`` module for :func:`stomax.bench.executors.run_ray`: tasks run
    in this process when fetched; the ``fail_at``-th ``get`` raises ``error``; ``stall``: no
    task ever finishes and the head does not answer."""

    def __init__(self, error: BaseException | None = None, fail_at: int = 2, stall: bool = False):
        import ray.exceptions

        self.exceptions = ray.exceptions
        self.error, self.fail_at, self.stall = error, fail_at, stall
        self.calls: dict = {}
        self.n_get = 0
        self.cancelled = 0

    def is_initialized(self):
        return True

    def cluster_resources(self):
        return {"CPU": 2.0}

    def get_runtime_context(self):
        return types.SimpleNamespace(gcs_address="127.0.0.1:9")  # discard port: nothing answers

    def remote(self, **_):
        def wrap(fn):
            def submit(*args):
                ref = object()
                self.calls[ref] = (fn, args)
                return ref
            return types.SimpleNamespace(remote=submit)
        return wrap

    def wait(self, refs, num_returns=1, timeout=None):
        if self.stall:
            import time

            time.sleep(min(timeout or 0.05, 0.05))
            return [], list(refs)
        return list(refs[:num_returns]), list(refs[num_returns:])

    def get(self, ref):
        self.n_get += 1
        if self.error is not None and self.n_get == self.fail_at:
            raise self.error
        fn, args = self.calls[ref]
        return fn(*args)

    def cancel(self, ref, force=False):
        self.cancelled += 1


@pytest.fixture
def fake_ray(monkeypatch):
    pytest.importorskip("ray", reason="ray is not installed (pip install 'stomax[ray]'): its exception "
                                      "classes are what these tests raise")

    def install(**kw):
        fake = FakeRay(**kw)
        monkeypatch.setitem(sys.modules, "ray", fake)
        return fake
    return install


def _ray_errors():
    import ray.exceptions as rex

    from stomax.bench.store import BenchStoreError

    return [
        ("raylet", rex.LocalRayletDiedError(), "raylet"),
        ("worker", rex.WorkerCrashedError(), "worker process died"),
        ("node", rex.NodeDiedError("node 1a2b died"), "Ray node died"),
        ("object", rex.ObjectLostError("ab" * 14, None, ""), "result was lost"),
        ("task", rex.RayTaskError("_ray_worker", "Traceback ...", MemoryError("no room")),
         "failed in a Ray worker (MemoryError: no room)"),
        ("stomax-error-in-worker", rex.RayTaskError("_ray_worker", "Traceback ...",
                                                    BenchStoreError("checkpoint differs")), None),
    ]


@pytest.mark.parametrize("case", range(6), ids=["raylet", "worker", "node", "object", "task", "stomax"])
def test_a_ray_failure_under_a_run_is_one_line_with_what_is_safe_and_how_to_resume(tmp_path, fake_ray, case):
    name, error, words = _ray_errors()[case]
    out = tmp_path / "run"
    fake = fake_ray(error=error, fail_at=3)
    line = assert_refused(run(*BENCH, "--executor", "ray", "--out", out))
    if words is None:  # a stomax error raised in a worker is shown as it is
        assert line == "Error: checkpoint differs"
        return
    assert words in line, line
    assert "2 of 4 shard(s) are safe on disk in" in line and str(out) in line, line
    resume = line.split("resume with: ", 1)[1]
    assert resume.startswith("stomax bench --model benchfake ") and "--executor ray" in resume
    assert f"--out {out}" in resume and "--plugin" in resume
    assert fake.cancelled == 1  # the one task left was cancelled
    assert len(list(out.rglob("s0_*.json"))) == 2
    # the command it names resumes: the two shards on disk are kept
    again = assert_ok(run(*BENCH, "--out", out))
    assert "2 already done, 2 to sample" in again.output


def test_a_head_that_stops_answering_ends_after_ray_timeout_in_one_line(tmp_path, fake_ray):
    import time

    fake_ray(stall=True)
    t0 = time.monotonic()
    line = assert_refused(run(*BENCH, "--executor", "ray", "--ray-timeout", "0.5", "--out", tmp_path / "run"))
    assert time.monotonic() - t0 < 30
    assert "head (GCS at 127.0.0.1:9) stopped answering for 0.5 s (--ray-timeout)" in line, line
    assert "0 of 4 shard(s) are safe on disk" in line and "resume with: stomax bench" in line


def test_resume_command_quotes_the_given_words():
    from stomax.bench.runner import resume_command

    assert resume_command(["stomax", "bench", "--samplers", "interp(p_prime=0.5)"], Path("/o u")) == \
        "stomax bench --samplers 'interp(p_prime=0.5)' --out '/o u'"
    assert resume_command(None, Path("/o")) == "the same stomax bench command with --out /o"


# ------------------------------------------------------ a damaged member inside an .npz

def corrupt_npy_header(npz: Path, member: str = "positions.npy") -> None:
    """Corrupt bytes in the .npy header of one member, the zip itself kept sound (CRCs
    rewritten): numpy then fails parsing the header (tokenize.TokenError)."""
    with zipfile.ZipFile(npz) as zin:
        items = [(i, zin.read(i.filename)) for i in zin.infolist()]
    with zipfile.ZipFile(npz, "w") as zout:
        for info, data in items:
            if info.filename == member:
                data = data.replace(b"{'descr'", b"{(descr'", 1)
            zout.writestr(info, data)


def test_corrupt_npy_header_really_raises_token_error(tmp_path):
    import tokenize

    p = tmp_path / "m.npz"
    np.savez(p, positions=np.zeros((1, 2, 3), np.float32))
    corrupt_npy_header(p)
    with pytest.raises(tokenize.TokenError), np.load(p) as z:
        z["positions"]


def test_a_shard_unreadable_inside_is_set_aside_and_sampled_again(tmp_path):
    out = tmp_path / "run"
    assert_ok(run(*BENCH, "--out", out))
    clean = json.loads((out / "results.json").read_text())["rows"]
    npz = sorted(out.rglob("s0_*.npz"))[1]
    corrupt_npy_header(npz)
    man = npz.with_suffix(".json")  # damaged before its manifest recorded it: checksum sound
    m = json.loads(man.read_text())
    m["samples_sha256"] = _io.sha256_file(npz)
    man.write_text(json.dumps(m))
    assert_refused(run("bench", "report", "--out", out, "--no-progress", "--no-data-row"),
                   npz.name, "unreadable (TokenError")
    res = assert_ok(run(*BENCH, "--out", out))
    notice = [ln for ln in res.output.splitlines() if ln.startswith("damaged shard")]
    assert len(notice) == 1 and npz.name in notice[0] and "unreadable" in notice[0], res.output
    assert "1 to sample" in res.output
    assert list(npz.parent.glob(npz.stem + ".npz.damaged-*"))
    assert json.loads((out / "results.json").read_text())["rows"] == clean


def test_an_input_file_unreadable_inside_is_refused_in_one_line(tmp_path):
    p = tmp_path / "mols.npz"
    np.savez(p, positions=np.zeros((1, 2, 3), np.float32), atom_types=np.zeros((1, 2), np.int64),
             node_mask=np.ones((1, 2), bool))
    corrupt_npy_header(p)
    assert_refused(run("eval", p), str(p), "TokenError")


# --------------------------------------------------------- model / dataset mismatch

def test_a_model_benched_against_another_dataset_is_refused_before_anything_is_written(tmp_path):
    from stomax.plugins import adapters

    if "embedded" not in adapters():
        pytest.skip("the embedded adapter is not installed (pip install -e .)")
    out = tmp_path / "run"
    assert_refused(run("bench", "--dataset", "geom", "--steps", 2, "--n-samples", 1, "--no-progress",
                       "--out", out), "--dataset geom", "trained on qm9", "leave out --dataset")
    assert not out.exists()


# ------------------------------------------------- an address that answers but is not Ray

@pytest.fixture
def not_ray_server():
    """A TCP server on 127.0.0.1 that is not Ray: ``silent`` accepts and never answers, ``http``
    answers as an HTTP/1.1 server does."""
    import socket
    import threading

    servers, stop = [], threading.Event()

    def start(kind: str) -> str:
        srv = socket.socket()
        srv.bind(("127.0.0.1", 0))
        srv.listen(8)
        srv.settimeout(0.2)
        servers.append(srv)

        def serve():
            conns = []
            while not stop.is_set():
                try:
                    c, _ = srv.accept()
                except OSError:
                    continue
                conns.append(c)
                if kind == "http":
                    c.sendall(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n")
            for c in conns:
                c.close()
        threading.Thread(target=serve, daemon=True).start()
        return f"127.0.0.1:{srv.getsockname()[1]}"
    yield start
    stop.set()
    for s in servers:
        s.close()


@pytest.mark.parametrize("kind,seen", [("silent", "it sent nothing back within 2 s"),
                                       ("http", "it answered b'HTTP/1.1")])
def test_an_address_that_answers_but_is_not_ray_is_refused_before_out_is_written(tmp_path, not_ray_server,
                                                                                  kind, seen):
    import subprocess
    import time

    from _hardening import stomax_subprocess

    pytest.importorskip("ray", reason="ray is not installed (pip install 'stomax[ray]')")
    address, out = not_ray_server(kind), tmp_path / "run"
    t0 = time.monotonic()
    try:  # in a process of its own: a driver that waits on Ray's retries is ended, not awaited
        res = stomax_subprocess(*BENCH, "--executor", "ray", "--ray-address", address, "--out", out,
                                timeout=90, env={"STOMAX_RAY_CONNECT_TIMEOUT": "2"})
    except subprocess.TimeoutExpired:
        pytest.fail(f"--ray-address {address} ({kind}, not Ray): no answer within 90 s")
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("Error:")]
    assert res.returncode == 1 and len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    assert f"--ray-address {address}: a server listens there but it is not a Ray cluster's head" in lines[0]
    assert seen in lines[0], lines[0]
    assert time.monotonic() - t0 < 60
    assert not out.exists()
