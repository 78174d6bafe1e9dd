"""``stomax bench --executor ray`` on a real multi-node Ray cluster on this machine: a head and a
second node (``ray start --address``), each on 127.0.0.1 with free ports and its own temp dir,
all of their processes killed at the end (tests/ray_cluster.py).  Faults: the second node's
raylet killed mid-run (the run finishes, identical to ``--executor local``), the driver
SIGKILLed (no Ray worker is left; the resume is identical), the head killed (one line, the
shards on disk intact, the resume identical); and the joins refused before ``--out`` is
written (token authentication), or made explicit (``--ray-num-cpus`` while a cluster runs).
Sized for CI: the embedded model, 8 one-molecule shards of 40 steps."""
from __future__ import annotations

import json
import os
import re
import secrets
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from _hardening import REPO, assert_ok, run
from ray_cluster import LocalCluster, ray_available

REASON = ray_available()
pytestmark = pytest.mark.skipif(REASON is not None, reason=REASON or "")

ARGS = ("--samplers", "stomax", "--steps", 40, "--n-samples", 8, "--shard-size", 1, "--no-data-row",
        "--no-molecules", "--no-progress")
N_SHARDS = 8
#: what a results.json row must repeat whoever sampled it (not env, timing)
SAME = ("run_hash", "row_key", "label", "n", "n_molecules", "n_atoms", "complete", "atom_stability",
        "mol_stability", "validity", "uniqueness", "valid_and_unique", "per_seed")


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    from stomax.plugins import adapters

    if "embedded" not in adapters():
        pytest.skip("the embedded adapter is not installed (pip install -e .)")
    env = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "RAY_AUTH_MODE", "RAY_TMPDIR")}
    env.update(RAY_AUTH_TOKEN=secrets.token_hex(32),  # this cluster's own; nothing written to ~/.ray
               PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    c = LocalCluster(env)
    try:
        c.start_head(cpus=1)
        c.add_node("n2", cpus=1)
        yield c
    finally:
        left = c.stop()
    assert not left, f"Ray processes outlived the test: {left}"


@pytest.fixture(scope="module")
def reference(tmp_path_factory, cluster):
    """The same run with --executor local."""
    out = tmp_path_factory.mktemp("local") / "run"
    assert_ok(run("bench", *ARGS, "--out", out))
    return out


def driver(cluster, out, *extra, env=None, args=ARGS) -> subprocess.Popen:
    """``stomax bench ARGS --out OUT EXTRA`` in its own process, joined to ``cluster``."""
    return subprocess.Popen([sys.executable, "-c", "from stomax.cli import main; main()", "bench",
                             *map(str, args), "--out", str(out), *map(str, extra)],
                            env={**cluster.env, **(env or {})}, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def joined(cluster, *extra) -> tuple:
    return ("--executor", "ray", "--ray-address", cluster.address, *extra)


def finish(p: subprocess.Popen, timeout: float = 150) -> str:
    try:
        out, _ = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        out, _ = p.communicate()
        pytest.fail(f"stomax bench did not end within {timeout} s:\n{out[-3000:]}")
    return out


def wait_for(cond, timeout: float, what: str, p: subprocess.Popen | None = None) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if p is not None and p.poll() is not None:
            pytest.fail(f"stomax bench ended (exit {p.returncode}) before {what}:\n{finish(p)[-3000:]}")
        if time.monotonic() > deadline:
            pytest.fail(f"not within {timeout} s: {what}")
        time.sleep(0.1)


def done(out: Path) -> int:
    return len(list(Path(out).glob("shards/*/s*.json")))


def assert_same_as(out: Path, ref: Path) -> None:
    """Every shard bit-identical to the local run's, and the same table."""
    names = sorted(p.relative_to(ref) for p in ref.glob("shards/*/s*.npz"))
    assert names and names == sorted(p.relative_to(out) for p in out.glob("shards/*/s*.npz"))
    for name in names:
        with np.load(ref / name) as a, np.load(out / name) as b:
            for k in ("positions", "atom_types", "node_mask"):
                np.testing.assert_array_equal(a[k], b[k], err_msg=f"{name}: {k}")
    rows = [json.loads((d / "results.json").read_text())["rows"] for d in (ref, out)]
    assert [{k: r[k] for k in SAME} for r in rows[0]] == [{k: r[k] for k in SAME} for r in rows[1]]


def test_a_cluster_that_needs_a_token_this_process_lacks_is_named_before_out_is_written(cluster, tmp_path):
    out = tmp_path / "run"
    env = {k: v for k, v in cluster.env.items() if k != "RAY_AUTH_TOKEN"}
    env["HOME"] = str(tmp_path)  # no ~/.ray/auth_token either
    res = subprocess.run([sys.executable, "-c", "from stomax.cli import main; main()", "bench", *map(str, ARGS),
                          "--out", str(out), *joined(cluster)], env=env, capture_output=True, text=True,
                         timeout=120)
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("Error:")]
    assert res.returncode == 1 and len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    assert "token authentication" in lines[0] and "RAY_AUTH_TOKEN_PATH" in lines[0], lines[0]
    assert f"no token: there is no {tmp_path}/.ray/auth_token" in lines[0]
    assert "start the cluster" not in lines[0]
    assert not out.exists()


def test_executor_ray_says_which_running_cluster_it_joins_and_num_cpus_starts_a_private_one(cluster, tmp_path):
    here = {"RAY_TMPDIR": cluster.dirs["head"]}  # where `ray start --head` recorded the cluster
    port = str(cluster.gcs_port)
    small = ("--samplers", "stomax", "--steps", 5, "--n-samples", 2, "--no-data-row", "--no-molecules",
             "--no-progress")
    for extra, start, needle in [
            ((), "joining the Ray cluster already running on this machine at ",
             "--ray-num-cpus N starts a private"),
            (("--ray-num-cpus", 1), "starting a private local Ray with 1 CPU(s)", f":{port} is left alone")]:
        out = tmp_path / ("private" if extra else "joined")
        t0 = time.monotonic()
        p = driver(cluster, out, "--executor", "ray", *extra, env=here, args=small)
        text = finish(p)
        assert p.returncode == 0 and "Traceback" not in text, text[-3000:]
        line = [ln for ln in text.splitlines() if ln.startswith(start)]
        assert line and needle in line[0], text[-3000:]
        if not extra:
            assert f":{port} " in line[0]
        assert done(out) == 1
        print(f"{start}: {time.monotonic() - t0:.1f} s")


def test_faults_second_node_raylet_driver_sigkill_and_head(cluster, reference, tmp_path):
    # 1. the second node's raylet dies under a task: Ray retries it elsewhere, the run finishes
    out = tmp_path / "node"
    p = driver(cluster, out, *joined(cluster))
    wait_for(lambda: done(out) >= 1 and cluster.pids("n2", "ray::_ray_worker"), 120,
             "a shard on disk and a task running on the second node", p)
    assert cluster.kill("n2", "raylet/raylet"), "no raylet of the second node found"
    text = finish(p)
    assert p.returncode == 0 and "Traceback" not in text, text[-3000:]
    assert_same_as(out, reference)

    # 2. the driver SIGKILLed: its tasks end with it; the resume is identical
    out = tmp_path / "driver"
    p = driver(cluster, out, *joined(cluster))
    wait_for(lambda: done(out) >= 1, 120, "a shard on disk", p)
    p.send_signal(signal.SIGKILL)
    p.communicate()
    wait_for(lambda: not cluster.pids(None, "ray::_ray_worker"), 30,
             "no Ray worker still running a task of the killed driver")
    kept = done(out)
    assert 1 <= kept < N_SHARDS
    text = finish(driver(cluster, out, *joined(cluster)))
    assert f"({kept} already done, {N_SHARDS - kept} to sample" in text, text[-3000:]
    assert_same_as(out, reference)

    # 3. the head killed (GCS, raylet, everything but the driver): one line, shards intact
    out = tmp_path / "head"
    p = driver(cluster, out, *joined(cluster, "--ray-timeout", 5))
    wait_for(lambda: done(out) >= 1, 120, "a shard on disk", p)
    t0 = time.monotonic()
    assert cluster.kill("head", spare=(p.pid,))
    text = finish(p, timeout=90)
    took = time.monotonic() - t0
    errors = [ln for ln in text.splitlines() if ln.startswith("Error:")]
    assert p.returncode == 1 and len(errors) == 1 and "Traceback" not in text, text[-3000:]
    m = re.search(r"; (\d+) of 8 shard\(s\) are safe on disk in (.+); resume with: (stomax bench .+)$", errors[0])
    assert m, errors[0]
    assert took < 60, f"{took:.0f} s from the head's death to the error line"
    safe = int(m.group(1))
    assert safe == done(out) >= 1 and m.group(2) == str(out)
    assert "--executor ray" in m.group(3) and f"--out {out}" in m.group(3)
    from stomax import _io

    for man in out.glob("shards/*/s*.json"):  # intact: every sample file matches its manifest
        assert _io.sha256_file(man.with_suffix(".npz")) == json.loads(man.read_text())["samples_sha256"]
    res = assert_ok(run("bench", *ARGS, "--out", out))  # resumed here: the cluster is gone
    assert f"({safe} already done, {N_SHARDS - safe} to sample" in res.output
    assert_same_as(out, reference)
