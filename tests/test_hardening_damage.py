"""Hardening catalogue, class 7: damage is repaired.  A rerun sets a damaged shard aside
(``<name>.damaged-<UTC time>``) and samples it again, with a one-line notice; ``stomax data qm9``
checks the content it wrote (sha256), not a stamp; temporary files of killed runs are named so
they can be recognised and are removed by the next run."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from _hardening import unregister_bench_plugins  # noqa: F401
from _hardening import FAKE, assert_ok, assert_refused, run, temporaries, unregister_plugins
from stomax import _io

BENCH = ("bench", "--plugin", FAKE, "--model", "benchfake", "--no-progress", "--no-data-row",
         "--samplers", "default,stomax", "--n-samples", 20, "--shard-size", 5)


def rows(out):
    return [(r["label"], r["n"], r["atom_stability"], r["validity"], r["uniqueness"])
            for r in json.loads((out / "results.json").read_text())["rows"]]


@pytest.fixture(scope="module")
def clean_numbers(tmp_path_factory):
    out = tmp_path_factory.mktemp("clean") / "run"
    assert_ok(run(*BENCH, "--out", out))
    unregister_plugins()
    return rows(out)


def _edit(npz):
    z = dict(np.load(npz))
    z["positions"] = z["positions"] + 1.0
    np.savez(npz, **z)


DAMAGE = [
    ("edited-samples", lambda npz: _edit(npz), "does not match the sha256"),
    ("truncated-samples", lambda npz: npz.write_bytes(npz.read_bytes()[:100]), "does not match the sha256"),
    ("zeroed-samples", lambda npz: npz.write_bytes(b"\0" * npz.stat().st_size), "does not match the sha256"),
    ("samples-deleted", lambda npz: npz.unlink(), "missing"),
    ("manifest-garbage", lambda npz: npz.with_suffix(".json").write_text("{garbage"), "unreadable"),
]


@pytest.mark.parametrize("case,damage,why", DAMAGE, ids=[d[0] for d in DAMAGE])
def test_rerun_sets_a_damaged_shard_aside_and_resamples_it(tmp_path, clean_numbers, case, damage, why):
    out = tmp_path / "run"
    assert_ok(run(*BENCH, "--out", out))
    npz = sorted(out.rglob("s0_*.npz"))[1]
    damage(npz)
    res = assert_ok(run(*BENCH, "--out", out))
    notice = [ln for ln in res.output.splitlines() if ln.startswith("damaged shard")]
    assert len(notice) == 1 and npz.name in notice[0] and why in notice[0] and "sampled again" in notice[0]
    assert "1 to sample" in res.output
    aside = list(npz.parent.glob(npz.name.rsplit(".", 1)[0] + ".*.damaged-*"))
    assert aside, "the damaged files were not kept"
    assert rows(out) == clean_numbers
    again = assert_ok(run(*BENCH, "--out", out))  # repaired for good: nothing more to do
    assert "damaged shard" not in again.output and "0 to sample" in again.output


def test_report_on_a_damaged_shard_says_how_to_repair(tmp_path):
    out = tmp_path / "run"
    assert_ok(run(*BENCH, "--out", out))
    _edit(sorted(out.rglob("s0_*.npz"))[0])
    assert_refused(run("bench", "report", "--out", out, "--no-progress", "--no-data-row"),
                   "sha256", "rerun the same `stomax bench` command")


def test_temporaries_of_a_killed_run_are_removed_by_the_next(tmp_path):
    out = tmp_path / "run"
    assert_ok(run(*BENCH, "--out", out))
    shard_dir = next(out.rglob("s0_*.npz")).parent
    left = [shard_dir / ".s0_00000000_5.npz.stomax-tmp-999999-0a1b.npz", out / ".results.json.stomax-tmp-999999-ff",
            shard_dir / ".s0_00000005_5.json.x8y7.tmp"]  # the last: a name of older versions
    for p in left:
        p.write_bytes(b"partial")
    res = assert_ok(run(*BENCH, "--out", out))
    assert f"removed {len(left)} temporary file(s)" in res.output
    assert temporaries(out) == []


def test_sigkill_mid_write_leaves_a_recognisable_temporary_that_is_cleaned(tmp_path):
    target = tmp_path / "big.bin"
    code = ("import sys, time; from stomax._io import atomic_path\n"
            "with atomic_path(sys.argv[1]) as tmp:\n"
            "    f = open(tmp, 'wb'); f.write(b'x' * 1000); f.flush(); print('writing', flush=True); time.sleep(60)\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(_io.Path(__file__).resolve().parents[1]),
                                                        os.environ.get("PYTHONPATH", "")])}
    p = subprocess.Popen([sys.executable, "-c", code, str(target)], stdout=subprocess.PIPE, env=env, text=True)
    assert p.stdout.readline().strip() == "writing"
    p.kill()
    p.wait(10)
    tmps = [q for q in tmp_path.iterdir() if q.name != "big.bin"]
    assert len(tmps) == 1 and _io.is_temporary(tmps[0]) and f"-{p.pid}-" in tmps[0].name
    assert not target.exists()
    assert _io.clean_temporaries(tmp_path) == tmps
    assert list(tmp_path.iterdir()) == []


def test_temporaries_of_live_writers_are_kept(tmp_path):
    mine = _io.temp_name(tmp_path / "x.npz", ".npz")
    mine.write_bytes(b"in flight")
    old = tmp_path / ".y.npz.stomax-tmp-999999-00.npz"
    old.write_bytes(b"dead")
    assert _io.clean_temporaries(tmp_path) == [old]
    assert mine.exists()


def test_a_failed_atomic_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "a.json"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with _io.atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("killed")
    assert target.read_text() == "old" and list(tmp_path.iterdir()) == [target]


def test_qm9_cache_temporaries_of_dead_processes_are_removed(tmp_path, monkeypatch):
    from stomax.data import qm9

    monkeypatch.setenv("STOMAX_CACHE", str(tmp_path))
    dead = tmp_path / ".qm9_all_x.npz.stomax-tmp-999999-ab.npz"
    legacy = tmp_path / "tmpab12cd.tmp.npz"
    fresh_legacy = tmp_path / "tmpzz99yy.tmp.npz"
    for p in (dead, legacy, fresh_legacy):
        p.write_bytes(b"95 MB once")
    os.utime(legacy, (time.time() - 7200, time.time() - 7200))
    qm9._CLEANED.discard(tmp_path)
    assert qm9.cache_dir() == tmp_path
    assert not dead.exists() and not legacy.exists() and fresh_legacy.exists()


# ------------------------------------------------------------------ stomax data qm9: content, not stamps

@pytest.fixture(scope="module")
def qm9_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("qm9")
    assert_ok(run("data", "qm9", "--out", out, "--split", "valid", "--edm-layout", "--arrays", "--no-smiles"))
    return out


@pytest.mark.parametrize("name", ["qm9_valid.npz", "qm9/valid.npz"])
@pytest.mark.parametrize("damage", ["truncate", "flip-a-byte"])
def test_data_qm9_rewrites_a_damaged_output_whose_stamp_is_intact(qm9_out, name, damage):
    f = qm9_out / name
    good = f.read_bytes()
    if damage == "truncate":
        f.write_bytes(good[: len(good) // 2])
    else:
        b = bytearray(good)
        b[len(b) // 2] ^= 1
        f.write_bytes(bytes(b))
    res = assert_ok(run("data", "qm9", "--out", qm9_out, "--split", "valid", "--edm-layout", "--arrays",
                        "--no-smiles"))
    line = next(ln for ln in res.output.splitlines() if ln.endswith("written again)") and name.split("/")[-1] in ln)
    assert line.startswith("repaired")
    assert f.read_bytes() == good


def test_data_qm9_keeps_intact_outputs(qm9_out):
    before = {p: p.stat().st_mtime_ns for p in qm9_out.rglob("*.npz")}
    res = assert_ok(run("data", "qm9", "--out", qm9_out, "--split", "valid", "--edm-layout", "--arrays",
                        "--no-smiles"))
    files = [ln for ln in res.output.splitlines() if ln.split(" ", 1)[0] in ("kept", "written", "repaired")]
    assert [ln.split(" ", 1)[0] for ln in files] == ["kept", "kept"] and " 0.0 MB written," in res.output
    assert {p: p.stat().st_mtime_ns for p in qm9_out.rglob("*.npz")} == before
