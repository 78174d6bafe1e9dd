"""stomax bench --nfe / --spacing: step counts per sampler from an NFE budget, the NFE column,
OUT/nfe.png, spacing in a row's key, and runs whose shards record no NFE."""
from __future__ import annotations

import json
import re
import struct
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from stomax.bench.cli import bench_command
from stomax.bench.grid import BenchConfigError, Cell, parse_nfe, parse_spacings
from stomax.bench.worker import spacing_kwargs
from stomax.hookspecs import hookimpl
from stomax.plugins import register

from test_bench import FAKE, _unregister_bench_plugins, bench, cell_samples, results  # noqa: F401 - autouse

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def manifests(out) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(Path(out).glob("shards/*/s*.json"))]


def rows_by_label(out) -> dict[tuple, dict]:
    return {(r["label"], r["nfe_target"]): r for r in results(out)["rows"]}


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC and data[12:16] == b"IHDR", "not a PNG"
    return struct.unpack(">II", data[16:24])


# ------------------------------------------------------------------------ --nfe

def test_nfe_gives_each_sampler_its_steps_and_the_table_an_nfe_column(tmp_path):
    out = tmp_path / "run"
    res = bench("--samplers", "default,stomax,fake2call", "--nfe", "10,20", "--n-samples", 6,
                "--shard-size", 4, "--out", out)
    rows = rows_by_label(out)
    # one call a step + the final decode: 9 and 19 steps; two calls a step: 4 and 9 steps
    assert {k: (r["steps"], r["nfe"]) for k, r in rows.items()} == {
        ("default", 10): (9, 10), ("default", 20): (19, 20), ("stomax", 10): (9, 10), ("stomax", 20): (19, 20),
        ("fake2call", 10): (4, 9), ("fake2call", 20): (9, 19)}
    assert not any(r["nfe_computed"] for r in rows.values())
    # the NFE reported is what the shards' manifests record (the adapter's count), per chain
    for m in manifests(out):
        assert m["nfe"] == {"default": 1, "stomax": 1, "fake2call": 2}[m["cell"]["sampler"]] * m["cell"]["steps"] + 1
    assert "| Sampler | Steps | NFE | Atom stab. (%)" in res.output
    assert "| fake2call | 4 | 9 |" in res.output and "| default | 19 | 20 |" in res.output
    assert "NFE 10, 20 (network calls per chain)" in res.output
    lines = (out / "results.csv").read_text().splitlines()
    head = lines[0].split(",")
    assert head[4:8] == ["steps", "spacing", "nfe", "nfe_computed"]
    assert sorted(int(ln.split(",")[head.index("nfe")]) for ln in lines[1:]) == [9, 10, 10, 19, 20, 20]
    # the NFE never goes into the samples: the .npz holds the molecule arrays only
    for npz in out.glob("shards/*/s*.npz"):
        with np.load(npz) as z:
            assert set(z.files) <= {"positions", "atom_types", "node_mask", "charges"}


def test_nfe_with_the_few_step_solvers(tmp_path):
    """The issue's command: every solver at each budget; heun takes about half the steps."""
    out = tmp_path / "run"
    res = bench("--samplers", "default,stomax,dpmpp_2m,dpmpp_2m_sde,sa_solver,heun", "--nfe", "10,20",
                "--n-samples", 3, "--out", out)
    got = {(r["label"], r["nfe_target"]): (r["steps"], r["nfe"]) for r in results(out)["rows"]}
    # --spacing auto: the family on the model's uniform grid, the solvers on their logsnr one
    one_call = ("default", "stomax", "dpmpp_2m[logsnr]", "dpmpp_2m_sde(eta=1.0)[logsnr]",
                "sa_solver(order=2,tau=1.0)[logsnr]")
    assert got == {**{(lab, n): (n - 1, n) for lab in one_call for n in (10, 20)},
                   ("heun[logsnr]", 10): (5, 10), ("heun[logsnr]", 20): (10, 20)}  # 2 calls a step, Euler last
    assert "| heun[logsnr] | 5 | 10 |" in res.output
    assert "| sa_solver(order=2,tau=1.0)[logsnr] | 19 | 20 |" in res.output
    assert png_size(out / "nfe.png")[0] > 800


@pytest.mark.filterwarnings("ignore:stomax.evaluate.*beyond 1000 A")  # heun at 3 steps: far-flung atoms
def test_embedded_model_counts_its_network_calls_and_takes_the_spacing(tmp_path):
    """Through the embedded model's real chain: the NFE in the manifest is the loop's count, and a
    spacing changes the samples while uniform leaves the existing samplers' samples as they were."""
    import stomax
    from stomax.plugins import get_adapter

    def run(out, *extra):
        res = CliRunner().invoke(bench_command, ["--model", "embedded", "--n-samples", 2, "--no-progress",
                                                 "--no-data-row", "--no-molecules", "--out", str(out),
                                                 *map(str, extra)])
        assert res.exit_code == 0, res.output + repr(res.exception)
        return res

    run(tmp_path / "nfe", "--samplers", "dpmpp_2m,heun", "--nfe", 6, "--spacing", "uniform")
    rows = {r["label"]: r for r in results(tmp_path / "nfe")["rows"]}
    assert (rows["dpmpp_2m"]["steps"], rows["heun"]["steps"]) == (5, 3)
    assert all(r["nfe"] == 6 and not r["nfe_computed"] for r in rows.values())
    assert sorted(m["nfe"] for m in manifests(tmp_path / "nfe")) == [6, 6]
    run(tmp_path / "uni", "--samplers", "ddim", "--steps", 4)
    run(tmp_path / "log", "--samplers", "ddim", "--steps", 4, "--spacing", "logsnr")
    (uni,), (log,) = cell_samples(tmp_path / "uni").values(), cell_samples(tmp_path / "log").values()
    assert not np.array_equal(uni["positions"], log["positions"])
    # the bench (which passes spacing="uniform") gives the samples of the adapter's own call without it
    adapter = get_adapter("embedded")
    direct = adapter.sample_molecules(adapter.load_model(), 2, stomax.sampler("ddim"),
                                      n_steps=4, seed=0)
    for k in ("positions", "atom_types", "node_mask"):
        np.testing.assert_array_equal(direct[k], uni[k])


def test_nfe_draws_the_quality_vs_nfe_figure(tmp_path):
    out = tmp_path / "run"
    res = bench("--samplers", "default,fake2call", "--nfe", "10,20,50", "--n-samples", 5, "--out", out)
    png = out / "nfe.png"
    w, h = png_size(png)
    assert w > 800 and h > 200  # three panels side by side
    assert results(out)["figures"] == ["nfe.png"] and f"figure: {png}" in res.output
    png.unlink()
    res = CliRunner().invoke(bench_command, ["report", "--out", str(out), "--plugin", FAKE, "--no-progress",
                                             "--no-data-row"])
    assert res.exit_code == 0, res.output
    assert png.read_bytes()[:8] == PNG_MAGIC
    # a run with --steps draws no NFE figure
    bench("--samplers", "default", "--steps", "10,20", "--n-samples", 3, "--out", tmp_path / "steps")
    assert not (tmp_path / "steps" / "nfe.png").exists()


def test_binomial_error_bars():
    from stomax.bench.plots import binomial_error

    assert binomial_error(0.5, 100) == pytest.approx(0.05)
    assert binomial_error(0.9, 400) == pytest.approx(0.015)
    assert binomial_error(1.0, 10) == 0.0 and binomial_error(0.5, 0) == 0.0


def test_nfe_and_steps_are_exclusive_and_bad_budgets_are_one_line(tmp_path):
    res = bench("--samplers", "default", "--nfe", "10", "--steps", "20", "--out", tmp_path / "x", ok=False)
    assert res.exit_code != 0 and "--nfe and --steps are exclusive" in res.output
    assert "Traceback" not in res.output and not (tmp_path / "x").exists()
    res = bench("--samplers", "fake2call", "--nfe", "2", "--out", tmp_path / "y", ok=False)
    assert res.exit_code != 0 and "--nfe 2" in res.output and "fake2call" in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1 and not (tmp_path / "y").exists()
    for bad, match in (("ten", "integers"), ("0", ">= 1"), (",", "empty")):
        with pytest.raises(BenchConfigError, match=match):
            parse_nfe(bad)
    assert parse_nfe("50,10,50") == [50, 10]


def test_budgets_that_give_the_same_steps_are_one_row(tmp_path):
    out = tmp_path / "run"
    bench("--samplers", "fake2call", "--nfe", "10,11", "--n-samples", 3, "--out", out)
    assert [(r["steps"], r["nfe"]) for r in results(out)["rows"]] == [(4, 9), (5, 11)]
    bench("--samplers", "fake2call", "--nfe", "9,10", "--n-samples", 3, "--out", tmp_path / "b")
    assert [(r["steps"], r["nfe_target"]) for r in results(tmp_path / "b")["rows"]] == [(4, 9)]


def test_nfe_rerun_resumes_and_equals_the_steps_run(tmp_path):
    """--nfe only chooses step counts: its rows are the --steps rows of those counts."""
    out = tmp_path / "run"
    bench("--samplers", "default", "--nfe", "10,20", "--n-samples", 4, "--out", out)
    again = bench("--samplers", "default", "--nfe", "10,20", "--n-samples", 4, "--out", out)
    assert "2 already done, 0 to sample" in again.output
    bench("--samplers", "default", "--steps", "9,19", "--n-samples", 4, "--out", tmp_path / "steps")
    assert [r["row_key"] for r in results(out)["rows"]] == [r["row_key"] for r in results(tmp_path / "steps")["rows"]]


# ------------------------------------------------------------------------ old shards

def test_shards_without_nfe_report_a_computed_nfe(tmp_path):
    out = tmp_path / "old"
    bench("--samplers", "default,fake2call", "--steps", "native,6", "--n-samples", 4, "--out", out)
    measured = {(r["label"], r["steps"]): r["nfe"] for r in results(out)["rows"]}
    for p in out.glob("shards/*/s*.json"):  # as written before NFE was counted
        m = json.loads(p.read_text())
        del m["nfe"]
        p.write_text(json.dumps(m))
    res = CliRunner().invoke(bench_command, ["report", "--out", str(out), "--plugin", FAKE, "--no-progress",
                                             "--no-data-row"])
    assert res.exit_code == 0, res.output
    rows = {(r["label"], r["steps"]): r for r in results(out)["rows"]}
    # steps x calls per step + the final call; the native grid's length is the model's: unknown
    assert rows[("default", 6)]["nfe"] == 7 and rows[("fake2call", 6)]["nfe"] == 13
    assert rows[("default", 6)]["nfe"] == measured[("default", 6)]
    assert rows[("default", 6)]["nfe_computed"] and rows[("fake2call", 6)]["nfe_computed"]
    assert rows[("default", None)]["nfe"] is None and not rows[("default", None)]["nfe_computed"]
    assert "| default | 6 | 7† |" in res.output and "| default | native | – |" in res.output
    assert "† computed as steps × calls per step + final calls" in res.output


class _PreNfeAdapter:
    """An adapter written before spacings and NFE counting (its sample_molecules takes no
    spacing= and reports no nfe)."""

    def __init__(self):
        import test_bench_fakes as fakes

        class Old(fakes.FakeAdapter):
            name = "benchfake-old"

            def sample_molecules(self, model, n_samples, sampler, *, n_steps=None, seed=0, first_index=0,
                                 batch_size=100, progress=None):
                out = super().sample_molecules(model, n_samples, sampler, n_steps=n_steps, seed=seed,
                                               first_index=first_index, batch_size=batch_size, progress=progress)
                out.pop("nfe")
                return out

        self.adapter = Old()

    @hookimpl
    def stomax_adapters(self):
        return [self.adapter]


def test_nfe_refuses_models_with_different_final_calls(tmp_path):
    import test_bench_fakes as fakes

    class TwoFinal(fakes.FakeAdapter):
        name = "benchfake-2final"
        final_calls = 2

    plugin = _PreNfeAdapter()
    plugin.adapter = TwoFinal()
    register(plugin, name="bench-plugin:two-final")
    res = bench("--model", "benchfake-2final", "--samplers", "default", "--nfe", 10, "--out", tmp_path / "x",
                ok=False)
    assert res.exit_code != 0 and "benchfake: 1, benchfake-2final: 2" in res.output, res.output
    assert "separate runs" in res.output and not (tmp_path / "x").exists()
    res = CliRunner().invoke(bench_command, ["--model", "benchfake-2final", "--samplers", "default", "--nfe", "10",
                                             "--n-samples", "2", "--no-progress", "--no-data-row",
                                             "--out", str(tmp_path / "alone")])
    assert res.exit_code == 0, res.output
    assert {(r["steps"], r["nfe"]) for r in results(tmp_path / "alone")["rows"]} == {(8, 10)}


def test_an_adapter_without_spacing_or_nfe_still_benches(tmp_path):
    register(_PreNfeAdapter(), name="bench-plugin:pre-nfe")
    run = ["--model", "benchfake-old", "--no-progress", "--no-data-row", "--samplers", "stomax",
           "--n-samples", 3]
    res = CliRunner().invoke(bench_command, [*run, "--nfe", "8", "--out", str(tmp_path / "a")])
    assert res.exit_code == 0, res.output
    (row,) = results(tmp_path / "a")["rows"]
    assert (row["steps"], row["nfe"], row["nfe_computed"]) == (7, 8, True)
    assert all("nfe" not in m for m in manifests(tmp_path / "a"))
    res = CliRunner().invoke(bench_command, [*run, "--spacing", "logsnr", "--out", str(tmp_path / "b")])
    assert res.exit_code != 0 and "benchfake-old" in res.output and "--spacing uniform" in res.output
    assert len(res.output.strip().splitlines()) == 1 and not (tmp_path / "b").exists()


# ------------------------------------------------------------------------ --spacing

def test_uniform_cells_keep_the_keys_of_runs_from_before_spacings():
    # keys written by stomax before --spacing existed (cell spec without a spacing entry)
    assert Cell("default", {}, 20).key() == "245ea044e69f"
    assert Cell("stomax", {}, 20, spacing="uniform").key() == "d99e3fce5b4e"
    assert Cell("ddim", {}, 20).key() == "7a0323ddbe9e"
    assert Cell("stomax", {}, 20, spacing="logsnr").key() not in ("d99e3fce5b4e",
                                                                  Cell("stomax", {}, 20, spacing="karras").key())
    assert "spacing" not in Cell("ddim", {}, 20).spec()


def test_spacing_reaches_the_adapter_and_is_part_of_the_key(tmp_path):
    out = tmp_path / "run"
    base = ["--samplers", "stomax", "--steps", 10, "--n-samples", 6, "--shard-size", 3]
    bench(*base, "--spacing", "logsnr", "--out", out)
    (row,) = results(out)["rows"]
    assert row["spacing"] == "logsnr" and row["label"] == "stomax[logsnr]"
    assert all(m["cell"]["spacing"] == "logsnr" for m in manifests(out))
    bench(*base, "--out", tmp_path / "uniform")
    (uni,) = results(tmp_path / "uniform")["rows"]
    assert uni["row_key"] != row["row_key"] and uni["label"] == "stomax" and uni["spacing"] == "uniform"
    # the fake's molecules depend on the spacing it was given: the adapter got it
    (a,), (b,) = cell_samples(out).values(), cell_samples(tmp_path / "uniform").values()
    assert not np.array_equal(a["positions"], b["positions"])
    before = sorted(p.name for p in out.rglob("*"))
    res = bench(*base, "--spacing", "karras", "--out", out, ok=False)
    assert res.exit_code != 0 and "another configuration" in res.output
    assert 'cells[0].spacing: was "logsnr", now "karras"' in res.output, res.output
    res = bench(*base, "--out", out, ok=False)  # uniform: the key an old run had
    assert 'cells[0].spacing: was "logsnr", now not set' in res.output, res.output
    assert sorted(p.name for p in out.rglob("*")) == before


def test_spacing_list_and_inline_spacing(tmp_path):
    out = tmp_path / "run"
    bench("--samplers", "default,stomax(spacing=karras)", "--spacing", "uniform,logsnr", "--nfe", 10,
          "--n-samples", 3, "--out", out)
    rows = results(out)["rows"]
    assert [(r["label"], r["spacing"], r["steps"]) for r in rows] == [
        ("default", "uniform", 9), ("default[logsnr]", "logsnr", 9), ("stomax[karras]", "karras", 9)]
    sdfs = sorted(p.name for p in (out / "molecules").glob("*.sdf"))
    assert sdfs == ["default.sdf", "default_logsnr.sdf", "stomax_karras.sdf"]
    for bad in ("linear", "uniform,cosine", ""):
        with pytest.raises(BenchConfigError, match=re.escape("--spacing expects uniform | logsnr | karras | auto")):
            parse_spacings(bad)
    res = bench("--samplers", "stomax(spacing=cosine)", "--out", tmp_path / "x", ok=False)
    assert res.exit_code != 0 and "'cosine'" in res.output


def test_spacing_kwargs_follow_the_adapters_signature():
    class Takes:
        name = "takes"

        def sample_molecules(self, model, n, sampler, *, n_steps=None, spacing="uniform"):
            pass

    class Kwargs:
        name = "kwargs"

        def sample_molecules(self, model, n, sampler, **kwargs):
            pass

    class Old:
        name = "old"

        def sample_molecules(self, model, n, sampler, *, n_steps=None):
            pass

    assert spacing_kwargs(Takes(), "uniform") == {"spacing": "uniform"}
    assert spacing_kwargs(Kwargs(), "karras") == {"spacing": "karras"}
    assert spacing_kwargs(Old(), "uniform") == {}
    with pytest.raises(BenchConfigError, match="adapter 'old' samples on its uniform grid only"):
        spacing_kwargs(Old(), "logsnr")
