"""Hardening catalogue, class 8: an unreachable --ray-address is refused within a bounded wait,
`stomax status` on a missing folder is refused, and every output is written with the user's
umask (never mkstemp's 0600)."""
from __future__ import annotations

import os
import socket
import stat
import time

import pytest

from _hardening import unregister_bench_plugins  # noqa: F401
from _hardening import FAKE, FIX, assert_ok, assert_refused, run
from stomax import _io
from stomax.bench.executors import check_ray_address
from stomax.bench.grid import BenchConfigError


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_ray_address_is_refused_quickly(tmp_path):
    pytest.importorskip("ray")
    addr = f"127.0.0.1:{_free_port()}"
    t0 = time.time()
    res = run("bench", "--plugin", FAKE, "--model", "benchfake", "--executor", "ray", "--ray-address", addr,
              "--no-progress", "--out", tmp_path / "o")
    assert_refused(res, f"--ray-address {addr}", "ray start --head")
    assert time.time() - t0 < 30
    assert not (tmp_path / "o").exists(), "the run started before the address was checked"


@pytest.mark.parametrize("addr", ["foo", "host:notaport", ":"])
def test_malformed_ray_address_is_refused(addr):
    with pytest.raises(BenchConfigError, match="expected HOST:PORT"):
        check_ray_address(addr)


def test_silent_ray_address_answers_or_is_refused_within_the_bound():
    """A listener that never accepts (full backlog) or a black-holed address: bounded wait."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(0)
    fillers = []
    try:
        port = srv.getsockname()[1]
        for _ in range(8):  # fill the accept queue so that further connects hang
            c = socket.socket()
            c.setblocking(False)
            c.connect_ex(("127.0.0.1", port))
            fillers.append(c)
        t0 = time.time()
        try:
            check_ray_address(f"127.0.0.1:{port}", timeout=1.0)
        except BenchConfigError as exc:
            assert "127.0.0.1" in str(exc)
        assert time.time() - t0 < 5
    finally:
        for c in fillers:
            c.close()
        srv.close()


@pytest.mark.parametrize("addr", ["auto", "local", "anyscale://x"])
def test_ray_addresses_that_ray_resolves_pass_through(addr):
    check_ray_address(addr)


def test_status_on_a_missing_path_is_refused():
    assert_refused(run("status", "--path", "/nonexistent/checkout"), "/nonexistent/checkout", "does not exist")


# ------------------------------------------------------------------ umask, not 0600

@pytest.fixture
def umask_027():
    old = os.umask(0o027)
    yield 0o640
    os.umask(old)


def modes(root):
    return {p.name: stat.S_IMODE(p.stat().st_mode) for p in root.rglob("*") if p.is_file() and p.name != ".lock"}


def test_bench_outputs_follow_the_umask(tmp_path, umask_027):
    assert_ok(run("bench", "--plugin", FAKE, "--model", "benchfake", "--no-progress", "--no-data-row",
                  "--samplers", "stomax", "--n-samples", 5, "--out", tmp_path / "run"))
    m = modes(tmp_path / "run")
    assert m and set(m.values()) == {umask_027}, m


def test_eval_molecules_and_data_outputs_follow_the_umask(tmp_path, umask_027):
    assert_ok(run("eval", FIX / "qm9_sample.xyz", "--molecules", tmp_path / "m.jsonl"))
    assert modes(tmp_path)["m.jsonl"] == umask_027
    assert_ok(run("data", "qm9", "--out", tmp_path / "d", "--split", "test"))
    m = modes(tmp_path / "d")
    assert m and set(m.values()) == {umask_027}, m


def test_a_rewrite_keeps_the_permissions_the_user_gave(tmp_path):
    f = tmp_path / "r.json"
    f.write_text("{}")
    f.chmod(0o604)
    _io.write_json_atomic(f, {"a": 1})
    assert stat.S_IMODE(f.stat().st_mode) == 0o604 and f.read_text().startswith("{")


@pytest.mark.parametrize("mask", [0o022, 0o002, 0o077])
def test_atomic_writes_use_the_umask(tmp_path, mask):
    old = os.umask(mask)
    try:
        _io.write_text_atomic(tmp_path / "x.txt", "x")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "x.txt").stat().st_mode) == 0o666 & ~mask
