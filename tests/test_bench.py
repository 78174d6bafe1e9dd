"""stomax bench: grid, shards, resume after SIGKILL, refusal of a changed config, determinism
(batch size, shard size, workers), merged-shard metrics, reports, figure, Ray executor."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from stomax.bench.cli import bench_command
from stomax.bench.evaluation import merge_arrays
from stomax.bench.grid import BenchConfigError, expand, parse_param, parse_samplers, parse_seeds, parse_steps
from stomax.bench.plan import plan_from_record
from stomax.bench.store import Store
from stomax.plugins import get_plugin_manager

FAKE = str(Path(__file__).with_name("test_bench_fakes.py"))
REPO = Path(__file__).resolve().parents[1]
SPEC3_KEYS = ("atom_stability", "mol_stability", "validity", "uniqueness", "valid_and_unique",
              "novelty", "n_molecules", "n_atoms", "dataset", "protocol", "stomax_version")
METRICS = ("atom_stability", "mol_stability", "validity", "uniqueness", "valid_and_unique",
           "n_molecules", "n_atoms")


@pytest.fixture(autouse=True)
def _unregister_bench_plugins():
    """--plugin registers the fake adapter in this process; take it out after each test."""
    yield
    pm = get_plugin_manager()
    for name, plugin in list(pm.list_name_plugin()):
        if name and name.startswith("bench-plugin:"):
            pm.unregister(plugin)


def bench(*args, ok=True):
    res = CliRunner().invoke(bench_command, ["--plugin", FAKE, "--model", "benchfake", "--no-progress",
                                             "--no-data-row", *map(str, args)])
    if ok:
        assert res.exit_code == 0, res.output + repr(res.exception)
    return res


def results(out) -> dict:
    return json.loads((Path(out) / "results.json").read_text())


def numbers(out) -> list[tuple]:
    """What must not change between equivalent runs: the cells and their metrics."""
    return [(r["label"], r["steps"], r["row_key"], r["n"], tuple(r[k] for k in METRICS))
            for r in results(out)["rows"]]


def cell_samples(out) -> dict:
    """Merged molecule arrays of each cell (seed by seed, molecules in global index order)."""
    store = Store(out)
    plan = plan_from_record(store.read_run())
    out_d = {}
    for _, _, key in plan.rows():
        refs = sorted(plan.shards_of_key(key), key=lambda r: (r.seed, r.first_index))
        out_d[key] = merge_arrays([store.load_shard(r)[0] for r in refs])
    return out_d


def assert_same_samples(a: dict, b: dict):
    assert a.keys() == b.keys()
    for k in a:
        ma, mb = a[k]["node_mask"], b[k]["node_mask"]
        n = max(ma.shape[1], mb.shape[1])
        pad = lambda x, w: np.pad(x, [(0, 0), (0, w - x.shape[1])] + [(0, 0)] * (x.ndim - 2))  # noqa: E731
        np.testing.assert_array_equal(pad(ma, n), pad(mb, n))
        m = pad(ma, n)
        np.testing.assert_array_equal(pad(a[k]["atom_types"], n)[m], pad(b[k]["atom_types"], n)[m])
        np.testing.assert_array_equal(pad(a[k]["positions"], n)[m], pad(b[k]["positions"], n)[m])


# ------------------------------------------------------------------------------- grid

def test_param_grid_product_and_interpolation_axes():
    cells = expand(parse_samplers("default,stomax,interp"),
                   [parse_param("p_prime=0,0.5,1"), parse_param("p_double_prime=0,0.5"),
                    parse_param("temperature=1,0.9")], parse_steps("20,50"))
    # default 2 temps, stomax 2 temps, interp (3 + 2 axes points) x 2 temps -> 14, x 2 steps
    assert len(cells) == 28
    labels = {c.label() for c in cells}
    assert "interp(p_prime=0.5,temperature=0.9)" in labels and "interp(p_double_prime=0.0)" in labels
    assert not any("p_prime" in c.params and "p_double_prime" in c.params for c in cells)
    # 0 and 0.0 are one cell (the key comes from the built sampler)
    a = expand(parse_samplers("interp"), [parse_param("p_prime=0,0.0")], [None])
    b = expand(parse_samplers("interp(p_prime=0.0)"), [], [None])
    assert len(a) == 1 and a[0].key() == b[0].key()
    assert parse_seeds("0-2,7") == [0, 1, 2, 7] and parse_steps("native,50") == [None, 50]


@pytest.mark.parametrize("samplers, params, match", [
    ("nosuch", [], "unknown sampler"),
    ("default,stomax", ["p_prime=0.5"], "taken by none"),
    ("interp", [], "exactly one of p_prime"),
    ("interp", ["p_prime=1.5"], "p_prime"),
    ("stomax", ["seed=1"], "sets 'seed' itself"),
    ("stomax", ["temperature=1", "temperature=2"], "more than once"),
])
def test_bad_grids_are_refused_before_anything_runs(samplers, params, match):
    with pytest.raises(BenchConfigError, match=match):
        expand(parse_samplers(samplers), [parse_param(p) for p in params], [50])


# ------------------------------------------------------------------------ end to end

def test_bench_writes_shards_manifests_and_reports(tmp_path):
    out = tmp_path / "run"
    res = bench("--samplers", "default,stomax,ddim", "--n-samples", 30, "--shard-size", 12,
                "--seeds", "0,1", "--steps", 20, "--out", out)
    assert "| default |" in res.output and "V*U (%)" in res.output
    doc = results(out)
    assert [r["label"] for r in doc["rows"]] == ["default", "stomax", "ddim"]
    for r in doc["rows"]:
        assert set(SPEC3_KEYS) <= set(r)
        assert r["seeds"] == [0, 1] and r["n"] == 60 and r["n_molecules"] == 60 and r["complete"]
        assert r["sampler"] in ("default", "stomax", "ddim") and r["params"] == {} and r["steps"] == 20
        assert r["dataset"] == "qm9" and r["protocol"] == "edm"
        assert set(r["per_seed"]) == {"0", "1"} and r["std"]["mol_stability"] is not None
    # 3 cells x 2 seeds x ceil(30/12) = 18 shards, each with its manifest
    mans = sorted((out / "shards").rglob("s*.json"))
    assert len(mans) == 18 and len(list((out / "shards").rglob("s*.npz"))) == 18
    m = json.loads(mans[0].read_text())
    for k in ("run_hash", "stomax_version", "cell", "model", "model_info", "seed", "first_index", "count",
              "molecule_seeds", "env", "timing", "samples_sha256"):
        assert k in m
    assert m["model_info"]["checkpoint_sha256"] == "fake-checkpoint-v1"
    assert m["noise"] == "per_molecule" and "rng" not in m["cell"]["sampler_config"]
    assert len(m["molecule_seeds"]) == m["count"]
    md = (out / "results.md").read_text()
    assert "30 molecules x 2 seeds" in md and "20 steps" in md and "CPU" in md
    csv_lines = (out / "results.csv").read_text().splitlines()
    assert len(csv_lines) == 4 and csv_lines[0].startswith("model,sampler,label")
    assert not list(out.rglob("*.tmp*"))


def test_metrics_are_computed_on_the_merged_shards(tmp_path):
    from stomax.evaluate import evaluate

    out = tmp_path / "run"
    bench("--samplers", "stomax", "--n-samples", 40, "--shard-size", 7, "--seeds", "0,1", "--out", out)
    (arrays,) = cell_samples(out).values()
    direct = evaluate(arrays["positions"], arrays["atom_types"], arrays["node_mask"], dataset="qm9").metrics
    row = results(out)["rows"][0]
    for k in METRICS:
        assert row[k] == direct[k], k
    # templates repeat across shards: per-shard uniqueness would be far higher than the merged one
    assert row["uniqueness"] < 0.5


def test_rerun_reuses_every_shard_and_gives_the_same_numbers(tmp_path):
    out = tmp_path / "run"
    bench("--samplers", "default,stomax", "--n-samples", 20, "--shard-size", 8, "--out", out)
    first = numbers(out)
    res = bench("--samplers", "default,stomax", "--n-samples", 20, "--shard-size", 8, "--out", out)
    assert "6 already done, 0 to sample" in res.output
    assert numbers(out) == first
    # shard size recorded in bench.json: rerunning without it resumes with the recorded one
    res = bench("--samplers", "default,stomax", "--n-samples", 20, "--out", out)
    assert "6 already done" in res.output


@pytest.mark.parametrize("change, what", [
    (["--steps", 30], "steps"),
    (["--n-samples", 21], "n_samples"),
    (["--seeds", "0,1"], "seeds"),
    (["--shard-size", 5], "shard_size"),
    (["--batch-size", 3], "batch_size"),
    (["--samplers", "default,ddim"], "cells"),
])
def test_changed_configuration_in_existing_out_is_refused(tmp_path, change, what):
    out = tmp_path / "run"
    base = {"--samplers": "default,stomax", "--n-samples": 20, "--shard-size": 8, "--steps": 20}
    bench(*[x for kv in base.items() for x in kv], "--out", out)
    before = sorted(p.name for p in out.rglob("*"))
    args = {**base, change[0]: change[1]}
    res = bench(*[x for kv in args.items() for x in kv], "--out", out, ok=False)
    assert res.exit_code != 0
    assert "another configuration" in res.output and what in res.output, res.output
    assert "never mixed" in res.output
    assert sorted(p.name for p in out.rglob("*")) == before


def test_batch_size_and_shard_size_do_not_change_samples_or_numbers(tmp_path):
    common = ["--samplers", "default,stomax,interp", "--param", "p_prime=0.5", "--n-samples", 23,
              "--seeds", "0,3", "--steps", 20]
    bench(*common, "--batch-size", 1, "--shard-size", 5, "--out", tmp_path / "a")
    bench(*common, "--batch-size", 64, "--shard-size", 23, "--out", tmp_path / "b")
    bench(*common, "--batch-size", 4, "--shard-size", 9, "--out", tmp_path / "c")
    sa = cell_samples(tmp_path / "a")
    for other in ("b", "c"):
        assert_same_samples(sa, cell_samples(tmp_path / other))
        ra, ro = numbers(tmp_path / "a"), numbers(tmp_path / other)
        assert [r[:2] + r[3:] for r in ra] == [r[:2] + r[3:] for r in ro]


def test_interpolation_sweep_draws_figure_and_report_rerenders(tmp_path):
    out = tmp_path / "sweep"
    res = bench("--samplers", "interp", "--param", "p_prime=0,0.5,1", "--param", "p_double_prime=0,0.5",
                "--n-samples", 12, "--out", out)
    png = out / "interp.png"
    assert png.exists() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "interp.png" in res.output and results(out)["figures"] == ["interp.png"]
    first = numbers(out)
    png.unlink()
    (out / "results.md").unlink()
    res = CliRunner().invoke(bench_command, ["report", "--out", str(out), "--plugin", FAKE, "--no-progress",
                                             "--no-data-row"])
    assert res.exit_code == 0, res.output
    assert png.exists() and (out / "results.md").exists() and numbers(out) == first
    res = CliRunner().invoke(bench_command, ["--report-only", "--out", str(out), "--no-progress",
                                             "--no-data-row"])
    assert res.exit_code == 0, res.output


def test_data_row_scores_training_molecules_the_same_way(tmp_path, monkeypatch):
    import stomax.data.qm9 as qm9
    import test_bench_fakes as fakes
    import stomax

    mols = fakes.ADAPTER.sample_molecules(None, 30, stomax.sampler("stomax", temperature=0.0), seed=9)
    monkeypatch.setattr(qm9, "load_split", lambda split: {**mols, "split": split})
    out = tmp_path / "run"
    res = CliRunner().invoke(bench_command, ["--plugin", FAKE, "--model", "benchfake", "--no-progress",
                                             "--samplers", "stomax", "--n-samples", 10, "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "| Data |" in res.output and "train split, 30 random molecules" in res.output
    data = results(out)["data_row"]  # at least 5000 molecules, here all 30 there are
    assert data["n_molecules"] == 30 and data["mol_stability"] > 0.5


def test_report_on_unfinished_run_marks_partial_rows(tmp_path):
    out = tmp_path / "run"
    bench("--samplers", "default,stomax", "--n-samples", 20, "--shard-size", 5, "--out", out)
    victims = sorted(out.glob("shards/*/s0_00000015_5.json"))
    assert len(victims) == 2
    victims[0].unlink()  # as if killed before this manifest was written
    res = CliRunner().invoke(bench_command, ["report", "--out", str(out), "--no-progress", "--no-data-row"])
    assert res.exit_code == 0, res.output
    rows = {r["row_key"]: r for r in results(out)["rows"]}
    folder = victims[0].parent.name  # <row name>-<row key>
    assert folder.startswith(("default-", "stomax-"))
    partial = rows[folder.rsplit("-", 1)[1]]
    assert not partial["complete"] and partial["n"] == 15 and "15/20*" in res.output
    assert "incomplete" in res.output


def test_tampered_shard_is_detected(tmp_path):
    out = tmp_path / "run"
    bench("--samplers", "stomax", "--n-samples", 10, "--out", out)
    npz = next(out.rglob("s0_*.npz"))
    z = dict(np.load(npz))
    z["positions"] = z["positions"] + 1.0
    np.savez(npz, **z)
    res = CliRunner().invoke(bench_command, ["report", "--out", str(out), "--no-progress", "--no-data-row"])
    assert res.exit_code != 0 and "sha256" in res.output


def test_unknown_model_and_missing_model_path_are_clear(tmp_path):
    res = bench("--model", "nosuch", "--out", tmp_path / "x", ok=False)
    assert res.exit_code != 0
    res = CliRunner().invoke(bench_command, ["--model", "nosuch", "--no-progress", "--out", str(tmp_path / "x")])
    assert res.exit_code != 0 and "no adapter named 'nosuch'" in res.output
    res = CliRunner().invoke(bench_command, ["--model", "edm", "--no-progress"])
    assert res.exit_code != 0 and "edm:PATH" in res.output


# ------------------------------------------------------------------ kill -9 and resume

def test_sigkill_mid_run_then_resume_equals_clean_run(tmp_path):
    out = tmp_path / "killed"
    args = ["--plugin", FAKE, "--model", "benchfake", "--samplers", "default,stomax", "--n-samples", 40,
            "--shard-size", 5, "--seeds", "0,1", "--steps", 20, "--no-progress", "--no-data-row"]
    cmd = [sys.executable, "-m", "stomax.bench", *map(str, args), "--out", str(out)]
    env = {**os.environ, "STOMAX_FAKE_DELAY": "0.03", "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=tmp_path)
    deadline = time.time() + 60
    try:
        while time.time() < deadline:
            if len(list(out.glob("shards/*/s*.json"))) >= 6:
                break
            assert proc.poll() is None, proc.stdout.read().decode()
            time.sleep(0.05)
        else:
            pytest.fail("the bench wrote no shards in 60 s")
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(10)
    assert proc.returncode == -signal.SIGKILL
    done = {p.parent.name + "/" + p.name: p.read_text() for p in out.glob("shards/*/s*.json")}
    assert 6 <= len(done) < 32, "kill landed mid-run"
    assert not (out / "results.json").exists()
    # every manifest on disk has its complete samples next to it
    for p in out.glob("shards/*/s*.json"):
        m = json.loads(p.read_text())
        z = np.load(p.with_suffix(".npz"))
        assert z["positions"].shape[0] == m["count"]

    res = subprocess.run(cmd, env={**env, "STOMAX_FAKE_DELAY": "0"}, capture_output=True, text=True,
                         cwd=tmp_path, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    assert f"{len(done)} already done, {32 - len(done)} to sample" in res.stdout
    again = {p.parent.name + "/" + p.name: p.read_text() for p in out.glob("shards/*/s*.json")}
    assert all(again[k] == v for k, v in done.items()), "a finished shard was sampled again"
    assert len(again) == 32
    assert not list(out.rglob("*.tmp*"))

    clean = tmp_path / "clean"
    bench(*args[4:-2], "--out", clean)
    assert numbers(out) == numbers(clean)
    assert_same_samples(cell_samples(out), cell_samples(clean))
    a, b = results(out), results(clean)
    assert a["run_hash"] == b["run_hash"]
    assert [{k: r[k] for k in SPEC3_KEYS} for r in a["rows"]] == [{k: r[k] for k in SPEC3_KEYS} for r in b["rows"]]


# --------------------------------------------------------------------------------- ray

def test_ray_missing_says_how_to_install(tmp_path, monkeypatch):
    import builtins

    real = builtins.__import__

    def no_ray(name, *a, **k):
        if name == "ray" or name.startswith("ray."):
            raise ImportError("No module named 'ray'")
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    res = bench("--executor", "ray", "--out", tmp_path / "r", ok=False)
    assert res.exit_code != 0 and "pip install 'stomax[ray]'" in res.output


def test_ray_executor_matches_local(tmp_path, monkeypatch):
    try:
        import ray
    except ImportError:
        pytest.skip("ray is not installed (pip install 'stomax[ray]'); the Ray executor test needs it")
    import secrets

    # this Ray's own token (Ray >= 2.5x turns token authentication on): none written to ~/.ray
    monkeypatch.setenv("RAY_AUTH_TOKEN", secrets.token_hex(32))
    common = ["--samplers", "default,stomax", "--n-samples", 8, "--shard-size", 3, "--seeds", "0,1",
              "--steps", 20]
    bench(*common, "--batch-size", 3, "--out", tmp_path / "local")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        res = bench(*common, "--executor", "ray", "--out", tmp_path / "ray")
    finally:
        ray.shutdown()
    assert "executor ray" in res.output
    assert_same_samples(cell_samples(tmp_path / "local"), cell_samples(tmp_path / "ray"))
    assert numbers(tmp_path / "local") == numbers(tmp_path / "ray")
    pids = {json.loads(p.read_text())["env"]["pid"] for p in (tmp_path / "ray").glob("shards/*/s*.json")}
    assert os.getpid() not in pids  # sampled in Ray worker processes


# ------------------------------------------------------------------- embedded model

def test_embedded_model_tiny_bench_is_deterministic_across_batch_and_shard_sizes(tmp_path):
    from stomax.plugins import adapters

    if "embedded" not in adapters():
        pytest.skip("the embedded adapter is not installed (pip install -e .)")
    try:
        from stomax.embedded.loader import weights_path

        with __import__("importlib").resources.as_file(weights_path()) as p:
            if not Path(p).exists():
                pytest.skip("no packaged embedded weights")
    except Exception as exc:  # noqa: BLE001
        pytest.skip(f"embedded weights unavailable: {exc}")

    def run(out, *extra):
        res = CliRunner().invoke(bench_command, ["--model", "embedded", "--samplers", "stomax",
                                                 "--n-samples", 4, "--steps", 2, "--no-progress",
                                                 "--no-data-row", "--out", str(out), *map(str, extra)])
        assert res.exit_code == 0, res.output + repr(res.exception)
        return res

    res = run(tmp_path / "a", "--batch-size", 1, "--shard-size", 3)
    assert "model embedded (checkpoint" in res.output and "| stomax |" in res.output
    run(tmp_path / "b", "--batch-size", 4, "--shard-size", 4)
    assert_same_samples(cell_samples(tmp_path / "a"), cell_samples(tmp_path / "b"))
    assert [r[:2] + r[3:] for r in numbers(tmp_path / "a")] == [r[:2] + r[3:] for r in numbers(tmp_path / "b")]
    man = json.loads(next((tmp_path / "a").glob("shards/*/s0_00000000_3.json")).read_text())
    assert man["model_info"]["checkpoint_sha256"] and man["model_info"]["dataset"] == "qm9"


def test_default_out_is_derived_from_the_config_so_a_rerun_resumes(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    first = bench("--samplers", "stomax", "--n-samples", 6)
    again = bench("--samplers", "stomax", "--n-samples", 6)
    assert "1 already done, 0 to sample" in again.output
    other = bench("--samplers", "stomax", "--n-samples", 7)
    assert "0 already done" in other.output
    runs = sorted(p.name for p in (tmp_path / "stomax-bench").iterdir())
    assert len(runs) == 2 and all(r.startswith("benchfake-") for r in runs)
    assert "stomax-bench/benchfake-" in first.output


def test_shards_of_another_run_are_never_mixed_in(tmp_path):
    out = tmp_path / "run"
    bench("--samplers", "stomax", "--n-samples", 10, "--shard-size", 5, "--out", out)
    man = next(out.glob("shards/*/s0_00000005_5.json"))
    m = json.loads(man.read_text())
    m["run_hash"] = "0" * 16  # e.g. left over after someone deleted bench.json and changed the config
    man.write_text(json.dumps(m))
    res = CliRunner().invoke(bench_command, ["report", "--out", str(out), "--no-progress", "--no-data-row"])
    assert res.exit_code == 0 and "5/10*" in res.output
    res = bench("--samplers", "stomax", "--n-samples", 10, "--shard-size", 5, "--out", out)
    assert "1 already done, 1 to sample" in res.output and results(out)["rows"][0]["complete"]


def test_several_models_in_one_table(tmp_path):
    other = tmp_path / "other_ckpt"
    other.mkdir()
    out = tmp_path / "run"
    res = bench("--model", f"benchfake:{other}", "--samplers", "default,stomax", "--n-samples", 8,
                "--out", out)
    rows = results(out)["rows"]
    assert [(r["model"], r["label"]) for r in rows] == [
        ("benchfake", "default"), ("benchfake", "stomax"),
        ("benchfake:other_ckpt", "default"), ("benchfake:other_ckpt", "stomax")]
    assert len({r["row_key"] for r in rows}) == 4
    assert "| Model | Sampler |" in res.output and "models benchfake" in res.output
    assert len(list(out.glob("shards/*/s*.json"))) == 4


def test_checkout_option_forms():
    from stomax.bench.runner import checkout_for

    assert checkout_for("edm:/m", ["/repo"]) == "/repo"
    assert checkout_for("edm:/m", ["unigem=/u", "edm=/e"]) == "/e"
    assert checkout_for("geobfn:/m", ["unigem=/u"]) is None
    assert checkout_for("embedded", ["/repo"]) is None


def test_a_second_bench_on_the_same_out_is_refused_while_one_runs(tmp_path):
    out = tmp_path / "run"
    with Store(out).lock():  # as if another `stomax bench --out run` were sampling
        res = bench("--samplers", "stomax", "--n-samples", 4, "--out", out, ok=False)
    assert res.exit_code != 0 and "another stomax bench" in res.output and str(os.getpid()) in res.output
    bench("--samplers", "stomax", "--n-samples", 4, "--out", out)  # lock released: runs


# ------------------------------------------------------------ upstream model (integration)

@pytest.mark.integration
def test_bench_on_an_upstream_edm_model_dir(tmp_path):
    """``stomax bench --model edm:DIR`` on a tiny random-weight EDM saved in EDM's own layout."""
    from conftest import upstream_repo
    from stomax import compat
    import upstream_models

    root = upstream_repo("edm")
    args = upstream_models.tiny_args("edm", timesteps=20)
    model, _, _ = upstream_models.build_model(root, args, seed=3)
    model_dir = upstream_models.save_model_dir(model, args, tmp_path / "model")
    try:
        out = tmp_path / "out"
        res = CliRunner().invoke(bench_command, [
            "--model", f"edm:{model_dir}", "--checkout", str(root), "--samplers", "default,stomax",
            "--n-samples", 4, "--steps", 5, "--shard-size", 2, "--batch-size", 2, "--no-progress",
            "--no-data-row", "--out", str(out)])
        assert res.exit_code == 0, res.output + repr(res.exception)
    finally:
        compat.forget_checkout(root)
    rows = results(out)["rows"]
    assert [r["label"] for r in rows] == ["default", "stomax"] and all(r["n"] == 4 for r in rows)
    man = json.loads(next(out.glob("shards/*/s0_00000000_2.json")).read_text())
    info = man["model_info"]
    assert len(info["checkpoint_sha256"]) == 64 and info["dataset"] == "qm9"
    assert info["upstream_commit"] is None or len(info["upstream_commit"]) == 40
    assert man["model"]["checkout"] == str(root)


def test_a_model_that_cannot_load_is_named_in_the_error(tmp_path):
    bad = tmp_path / "broken.pt"
    bad.write_bytes(b"")
    res = CliRunner().invoke(bench_command, ["--model", f"embedded:{bad}", "--no-progress", "--out", str(tmp_path / "o")])
    assert res.exit_code != 0 and "could not load the model" in res.output and "broken.pt" in res.output
    assert not (tmp_path / "o").exists()


def test_rows_write_their_molecules_as_sdf_and_png(tmp_path):
    from rdkit import Chem

    out = tmp_path / "run"
    bench("--samplers", "default,stomax(var=unigem)", "--n-samples", 12, "--shard-size", 5,
          "--steps", "3,4", "--png-molecules", 4, "--out", out)
    rows = results(out)["rows"]
    names = sorted(p.name for p in (out / "molecules").iterdir())
    assert len(names) == 2 * len(rows) and all(n.startswith(("3steps_", "4steps_")) for n in names)
    for r in rows:
        stem = out / "molecules" / f"{r['steps']}steps_{r['label'].replace('(', '_').rstrip(')')}"
        mols = list(Chem.SDMolSupplier(str(stem) + ".sdf", sanitize=False, removeHs=False))
        assert len(mols) == r["n"] == 12
        assert np.mean([m.GetIntProp("stomax_stable") for m in mols]) == pytest.approx(r["mol_stability"])
        assert np.mean([m.GetIntProp("stomax_valid") for m in mols]) == pytest.approx(r["validity"])
        assert (Path(str(stem) + ".png")).stat().st_size > 1000
    # shard folders carry the row name in front of the row key
    assert sorted(p.name.rsplit("-", 1)[1] for p in (out / "shards").iterdir()) == sorted(r["row_key"] for r in rows)
    # a deleted picture is redrawn by `report`; --no-molecules writes none
    victim = next((out / "molecules").glob("*.png"))
    victim.unlink()
    assert CliRunner().invoke(bench_command, ["report", "--out", str(out), "--no-progress",
                                              "--no-data-row"]).exit_code == 0
    assert victim.exists()
    out2 = tmp_path / "none"
    bench("--samplers", "default", "--n-samples", 3, "--no-molecules", "--out", out2)
    assert not (out2 / "molecules").exists()


def test_run_with_key_only_shard_folders_resumes_in_place(tmp_path):
    """Runs from before row names (shards/<row key>/) keep their folders and resume."""
    out = tmp_path / "old"
    bench("--samplers", "default,stomax", "--n-samples", 10, "--shard-size", 5, "--out", out)
    before = numbers(out)
    for d in list((out / "shards").iterdir()):  # make it look like an old run, one shard missing
        d.rename(d.with_name(d.name.rsplit("-", 1)[1]))
    victim = next((out / "shards").glob("*/s0_00000005_5.json"))
    victim.unlink()
    res = bench("--samplers", "default,stomax", "--n-samples", 10, "--shard-size", 5, "--out", out)
    assert "3 already done, 1 to sample" in res.output
    assert victim.exists() and numbers(out) == before
    assert all("-" not in d.name for d in (out / "shards").iterdir())


def test_upstream_chatter_goes_to_the_bench_log(tmp_path, monkeypatch):
    monkeypatch.setenv("STOMAX_FAKE_CHATTER", "1")
    out = tmp_path / "run"
    res = bench("--samplers", "default", "--n-samples", 3, "--out", out)
    assert "alphas2" not in res.output and "upstream stderr line" not in res.output
    assert "SyntaxWarning" not in res.output
    assert f"upstream output while loading the model (4 lines): {out / 'bench.log'}" in res.output
    log = (out / "bench.log").read_text()
    assert "loading --model benchfake" in log and "alphas2" in log and "upstream stderr line" in log
    assert "SyntaxWarning" in log
    monkeypatch.delenv("STOMAX_FAKE_CHATTER")
    again = bench("--samplers", "default", "--n-samples", 3, "--out", out)  # resumed, nothing printed
    assert "upstream output" not in again.output and (out / "bench.log").read_text() == log


def test_refused_runs_leave_no_upstream_log_behind(tmp_path, monkeypatch):
    import tempfile

    monkeypatch.setenv("TMPDIR", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    monkeypatch.setattr(tempfile, "tempdir", None)  # re-read TMPDIR
    monkeypatch.setenv("STOMAX_FAKE_CHATTER", "1")
    out = tmp_path / "run"
    bench("--samplers", "default", "--n-samples", 3, "--out", out)
    refused = bench("--samplers", "stomax", "--n-samples", 3, "--out", out, ok=False)  # another config
    assert refused.exit_code != 0 and "another configuration" in refused.output
    assert list((tmp_path / "tmp").iterdir()) == []


def test_local_workers_give_bit_identical_shards(tmp_path, monkeypatch):
    """The local executor's worker processes sample every shard as the serial run does."""
    import json

    from stomax.bench import executors
    from stomax.bench.runner import run_bench

    pooled = []
    real = executors.run_pool
    monkeypatch.setattr(executors, "run_pool", lambda tasks, **kw: pooled.append(len(tasks)) or real(tasks, **kw))
    kw = dict(model=["embedded"], samplers="default,stomax", steps="4", n_samples=4, shard_size=2,
              data_row=False, molecules=None, progress=False, echo=lambda *_: None)
    run_bench(out=str(tmp_path / "one"), workers=1, **kw)
    assert pooled == []
    run_bench(out=str(tmp_path / "two"), workers=2, **kw)
    assert pooled == [4]

    def shas(out):
        return {p.relative_to(out).as_posix(): json.loads(p.read_text())["samples_sha256"]
                for p in sorted((out / "shards").glob("*/s*.json"))}

    one, two = shas(tmp_path / "one"), shas(tmp_path / "two")
    assert len(one) == 4 and one == two
    def metrics(out):
        return [{k: v for k, v in r.items() if k not in ("env", "sampling_seconds")}
                for r in json.loads((out / "results.json").read_text())["rows"]]

    assert metrics(tmp_path / "one") == metrics(tmp_path / "two")


def test_cli_default_workers_are_the_cores_available():
    import os

    from stomax.bench.executors import default_workers

    assert default_workers("cpu") == len(os.sched_getaffinity(0)) and default_workers("cuda:0") == 1
