"""Hardening catalogue, class 1: RDKit scoring workers die with the process that started them,
also when it is SIGKILLed (or OOM-killed) while they work."""
from __future__ import annotations

import multiprocessing as mp
import os
import signal
import subprocess
import sys
import time
import uuid

import numpy as np
import pytest

from _hardening import FIX, REPO
from stomax.evaluate import _rdkit, evaluate

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")


def tagged(tag: str) -> list[int]:
    """Processes whose environment carries ``tag`` (children inherit it, re-parented or not)."""
    needle = f"STOMAX_ORPHAN_TAG={tag}".encode()
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/environ", "rb") as f:
                    if needle in f.read():
                        out.append(int(d))
            except OSError:
                pass
    return out


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ", 1)[1][0] != "Z"
    except OSError:
        return False


@pytest.fixture(scope="module")
def big_file(tmp_path_factory):
    """30,000 jittered QM9 molecules: parallel RDKit scoring takes several seconds."""
    with np.load(FIX / "qm9_sample.npz") as z:
        P, T, M = z["positions"], z["atom_types"], z["node_mask"]
    k = 100
    rng = np.random.default_rng(0)
    P = np.tile(P, (k, 1, 1)) + rng.normal(scale=0.05, size=(len(P) * k,) + P.shape[1:]).astype(np.float32)
    path = tmp_path_factory.mktemp("big") / "big.npz"
    np.savez(path, positions=P, atom_types=np.tile(T, (k, 1)), node_mask=np.tile(M, (k, 1)))
    return path


def kill_run_and_check_workers(args, sig, *, n_workers: int = 1, settle: float = 0.3, what: str = "scoring"):
    """Start the CLI with ``args`` (its processes tagged), wait for ``n_workers`` workers, send the
    run ``sig`` and assert that no worker outlives it."""
    tag = uuid.uuid4().hex
    env = {**os.environ, "STOMAX_ORPHAN_TAG": tag, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.Popen([sys.executable, "-c", "from stomax.cli import main; main()", *args],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    workers = []
    try:
        deadline = time.time() + 120
        while time.time() < deadline and len(workers) < n_workers:
            workers = [p for p in tagged(tag) if p != proc.pid and alive(p)]
            assert proc.poll() is None, "the run ended before its workers started"
            time.sleep(0.05)
        assert len(workers) >= n_workers, f"no {what} worker started in 120 s"
        time.sleep(settle)
        os.kill(proc.pid, sig)
        proc.wait(30)
        time.sleep(10)
        left = [p for p in tagged(tag) if alive(p)]
        assert left == [], f"{what} workers {left} outlived their parent"
    finally:
        for p in tagged(tag):
            try:
                os.kill(p, signal.SIGKILL)
            except OSError:
                pass
        if proc.poll() is None:
            proc.kill()


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["SIGKILL", "SIGTERM"])
def test_killing_a_scoring_run_leaves_no_worker(big_file, sig):
    kill_run_and_check_workers(["eval", str(big_file), "--n-jobs", "2"], sig)


def test_a_worker_whose_parent_is_already_gone_exits_at_once():
    """The fallback to PR_SET_PDEATHSIG: the initializer exits when the parent pid it was given
    is not its parent (the parent died between fork and prctl)."""
    ctx = mp.get_context("fork")
    p = ctx.Process(target=_rdkit._die_with_parent, args=(1 if os.getpid() != 1 else 2,))
    p.start()
    p.join(10)
    assert p.exitcode == 1


def test_parallel_scoring_with_the_guard_equals_serial_scoring():
    with np.load(FIX / "qm9_sample.npz") as z:
        P, T, M = (np.tile(z[k], (6,) + (1,) * (z[k].ndim - 1)) for k in ("positions", "atom_types", "node_mask"))
    a = evaluate(P, T, M, n_jobs=1)
    b = evaluate(P, T, M, n_jobs=2)
    assert [(m.valid, m.smiles) for m in a.molecules] == [(m.valid, m.smiles) for m in b.molecules]


def test_killing_a_bench_run_leaves_no_sampling_worker(tmp_path):
    """The local executor's worker processes (--workers 2) die with `stomax bench` on kill -9."""
    kill_run_and_check_workers(["bench", "--steps", "400", "--n-samples", "4", "--shard-size", "1", "--workers", "2",
                                "--no-data-row", "--no-progress", "--out", str(tmp_path / "b")],
                               signal.SIGKILL, n_workers=2, settle=2, what="sampling")
