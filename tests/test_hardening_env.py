"""Hardening catalogue, class 5: faults of the environment (read-only or full output folders,
corrupt files on disk, plugins that raise) give one line naming the path and the fix, and leave
nothing half-written behind.  Read-only and full folders are real (small tmpfs mounts as root,
chmod otherwise)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from _hardening import unregister_bench_plugins  # noqa: F401
from _hardening import (FAKE, break_deflate, FIX, assert_ok, assert_refused, read_only_dir, remount, run, temporaries,
                        tmpfs)
from stomax.plugins import get_plugin_manager

BENCH = ("bench", "--plugin", FAKE, "--model", "benchfake", "--no-progress", "--no-data-row")


def files(root):
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


# ------------------------------------------------------------------ read-only / full output folders

def test_bench_into_a_read_only_folder(tmp_path):
    with read_only_dir(tmp_path / "ro") as ro:
        assert_refused(run(*BENCH, "--n-samples", 5, "--out", ro / "run"), "--out", str(ro / "run"),
                       "choose another --out")
        assert not (ro / "run").exists()


def test_bench_into_a_full_disk_keeps_finished_shards_and_no_temporaries(tmp_path):
    with tmpfs(tmp_path / "full", "size=200k") as full:
        res = run(*BENCH, "--n-samples", 3000, "--shard-size", 1000, "--out", full / "run")
        line = assert_refused(res, "No space left on device", "free some space")
        assert ".npz" in line or ".json" in line
        assert temporaries(full) == []
        for man in (full / "run").rglob("s*.json"):  # every shard that counts is complete
            z = np.load(man.with_suffix(".npz"))
            assert len(z["positions"]) == json.loads(man.read_text())["count"]


def test_bench_report_on_a_read_only_run(tmp_path):
    with tmpfs(tmp_path / "m", "size=4m") as m:
        assert_ok(run(*BENCH, "--samplers", "stomax", "--n-samples", 10, "--out", m / "run"))
        (m / "run" / "results.json").unlink()
        remount(m, "ro")
        assert_refused(run("bench", "report", "--out", m / "run", "--no-progress", "--no-data-row"),
                       "results.json", "read-only")
        remount(m, "rw")
        assert temporaries(m) == []


def test_data_qm9_into_a_read_only_folder(tmp_path):
    with read_only_dir(tmp_path / "ro") as ro:
        assert_refused(run("data", "qm9", "--out", ro / "d", "--split", "valid"), str(ro / "d"))


def test_data_qm9_into_a_full_disk_leaves_nothing_half_written(tmp_path):
    with tmpfs(tmp_path / "full", "size=300k") as full:
        assert_refused(run("data", "qm9", "--out", full / "d", "--split", "valid"),
                       "qm9_valid.npz", "No space left on device")
        assert files(full) == []


def test_data_qm9_edm_layout_into_a_full_disk(tmp_path):
    with tmpfs(tmp_path / "full", "size=4m") as full:
        res = run("data", "qm9", "--out", full / "d", "--split", "valid", "--edm-layout", "--no-smiles")
        assert_refused(res, "No space left on device")
        assert temporaries(full) == []


@pytest.mark.parametrize("cmd", [("data", "qm9", "--split", "valid", "--out"), BENCH + ("--out",)],
                         ids=["data-qm9", "bench"])
def test_output_folder_below_a_file(tmp_path, cmd):
    (tmp_path / "f").write_text("a file")
    res = run(*cmd, tmp_path / "f" / "out")
    assert_refused(res, str(tmp_path / "f"), "Not a directory")


def test_eval_molecules_into_a_read_only_folder_fails_before_scoring(tmp_path):
    with read_only_dir(tmp_path / "ro") as ro:
        res = run("eval", FIX / "qm9_sample.npz", "--molecules", ro / "m.jsonl")
        assert_refused(res, "--molecules", "not writable")
        assert "stability" not in res.output


# ------------------------------------------------------------------ corrupt files on disk

def test_bench_report_on_a_shard_written_corrupt(tmp_path):
    """A shard whose compressed member is broken although its manifest matches it (written so,
    e.g. by a failing disk): the report names the shard and the fix, no zlib traceback."""
    from stomax.bench.store import sha256_file

    assert_ok(run(*BENCH, "--samplers", "stomax", "--n-samples", 10, "--out", tmp_path / "run"))
    npz = next((tmp_path / "run").rglob("s0_*.npz"))
    break_deflate(npz)
    man = npz.with_suffix(".json")
    m = json.loads(man.read_text())
    m["samples_sha256"] = sha256_file(npz)
    man.write_text(json.dumps(m))
    for f in (tmp_path / "run").rglob("metrics.json"):
        f.unlink()
    assert_refused(run("bench", "report", "--out", tmp_path / "run", "--no-progress", "--no-data-row"),
                   npz.name, "rerun")


def test_eval_on_a_bench_shard_with_a_corrupt_member(tmp_path):
    assert_ok(run(*BENCH, "--samplers", "stomax", "--n-samples", 10, "--out", tmp_path / "run"))
    npz = next((tmp_path / "run").rglob("s0_*.npz"))
    break_deflate(npz)
    assert_refused(run("eval", npz), npz.name, "zlib.error")


def test_corrupt_bench_json_is_named(tmp_path):
    assert_ok(run(*BENCH, "--samplers", "stomax", "--n-samples", 5, "--out", tmp_path / "run"))
    (tmp_path / "run" / "bench.json").write_text("{not json")
    assert_refused(run("bench", "report", "--out", tmp_path / "run", "--no-progress"), "bench.json", "not valid JSON")


# ------------------------------------------------------------------ --plugin

PLUGINS = [
    ("raises", "x = 1\nraise RuntimeError('boom')\n", ["RuntimeError: boom", "p.py:2"]),
    ("syntax-error", "def f(:\n", ["SyntaxError", "p.py:1"]),
    ("imports-missing-module", "import nothing_here_xyz\n", ["ModuleNotFoundError", "nothing_here_xyz"]),
    ("exits", "import sys\nsys.exit(3)\n", ["SystemExit: 3", "p.py:2"]),
    ("declares-a-non-list", "from stomax.hookspecs import hookimpl\n@hookimpl\ndef stomax_adapters():\n    return 5\n",
     ["stomax_adapters()", "TypeError"]),
    ("declares-non-adapters", "from stomax.hookspecs import hookimpl\n@hookimpl\ndef stomax_adapters():\n"
                              "    return ['x']\n", ["stomax_adapters()", "list of adapters"]),
]


@pytest.mark.parametrize("case,source,needles", PLUGINS, ids=[c[0] for c in PLUGINS])
def test_a_plugin_that_fails(tmp_path, case, source, needles):
    p = tmp_path / "p.py"
    p.write_text(source)
    res = run("bench", "--plugin", p, "--no-progress", "--out", tmp_path / "o")
    assert res.exit_code != 0 and "Traceback" not in res.output
    assert isinstance(res.exception, SystemExit)
    assert_refused(res, "--plugin", str(p), *needles, "fix the plugin")
    assert not any(n.startswith("bench-plugin:") for n, _ in get_plugin_manager().list_name_plugin() if n)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("spec,needles", [("nosuch_module_xyz", ["no module named 'nosuch_module_xyz'"]),
                                          ("json.nosuch", ["json.nosuch"]),
                                          ("missing_file.py", ["missing_file.py", "no such file"])])
def test_a_plugin_that_is_not_there(tmp_path, spec, needles):
    assert_refused(run("bench", "--plugin", spec, "--no-progress", "--out", tmp_path / "o"), "--plugin", *needles)


def test_bench_report_with_a_failing_plugin(tmp_path):
    assert_ok(run(*BENCH, "--samplers", "stomax", "--n-samples", 5, "--out", tmp_path / "run"))
    p = tmp_path / "bad.py"
    p.write_text("raise ValueError('nope')\n")
    assert_refused(run("bench", "report", "--out", tmp_path / "run", "--plugin", p, "--no-progress"),
                   str(p), "ValueError: nope")
