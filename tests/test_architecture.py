"""The plugin architecture as a user and a third party meet it: the one loop and its three hooks,
adapters registered through entry points, scoped shims, the package layout."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from importlib import metadata
from pathlib import Path

import pytest
import torch

import stomax
from stomax import loop, plugins
from stomax.errors import AdapterError
from stomax.hookspecs import hookimpl

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


# ------------------------------------------------------------------------ hook counting

class HookCounter:
    """A plugin that wraps the three hooks and counts their calls (it answers nothing)."""

    def __init__(self):
        self.calls = {"predict_eps": 0, "schedule": 0, "step": 0}

    @hookimpl(hookwrapper=True)
    def predict_eps(self, model, x_t, t, context):
        self.calls["predict_eps"] += 1
        yield

    @hookimpl(hookwrapper=True)
    def schedule(self, model, t):
        self.calls["schedule"] += 1
        yield

    @hookimpl(hookwrapper=True)
    def step(self, state, eps_hat, coeffs, noise, sampler):
        self.calls["step"] += 1
        yield


@pytest.fixture
def counter():
    c = HookCounter()
    plugins.register(c, name="hook-counter")
    yield c
    plugins.unregister(c)


def test_bench_on_the_embedded_model_calls_each_hook_once_per_step(counter, tmp_path):
    """A production run (`stomax bench` on the embedded model): per same-size batch and step, one
    predict_eps, one step, and one schedule per grid point (the value at s is reused as the next t)."""
    from stomax.bench.runner import run_bench
    from stomax.embedded.sample import draw_num_atoms

    steps, n = 7, 5
    run_bench(model=["embedded"], samplers="stomax", steps=str(steps), n_samples=n, data_row=False,
              out=str(tmp_path / "b"), progress=False, echo=lambda *_: None)
    batches = len(set(draw_num_atoms(0, range(n)).tolist()))  # one batch per atom count
    print(f"\nembedded bench, {steps} steps, {batches} batches: hook calls {counter.calls}")
    assert counter.calls == {"predict_eps": steps * batches, "step": steps * batches,
                             "schedule": (steps + 1) * batches}


def test_geobfn_forward_calls_each_hook_once_per_step(counter):
    """GeoBFN's patched forward (a stand-in bfn4MolEGNN, no checkout): coordinates and charge
    are one state, so one predict_eps, one schedule and one step per step."""
    sys.path.insert(0, str(HERE))
    try:
        from test_adapter_geobfn_unit import _FakeBFN
    finally:
        sys.path.remove(str(HERE))
    m = _FakeBFN()
    seg = torch.tensor([0] * 4 + [1] * 6)
    with stomax.use(m, "stomax"):
        traj = m(10, None, sample_steps=12, segment_ids=seg)
    assert len(traj) == 13
    assert counter.calls == {"predict_eps": 12, "step": 12, "schedule": 13}


# --------------------------------------------------------------------------- the sampler

@pytest.mark.parametrize("name,params", [("default", {}), ("markov", {"var": "posterior"}), ("ddim", {}),
                                         ("stomax", {"temperature": 0.8}), ("interp", {"p_prime": 0.25}),
                                         ("interp", {"p_double_prime": 0.5, "var": "unigem"})])
def test_sampler_config_round_trips(name, params):
    s = stomax.sampler(name, **params)
    again = stomax.Sampler.from_config(json.loads(json.dumps(s.config())))
    assert again == s and again.label() == s.label()
    x, e, z = torch.randn(3, 2, 5, 3)
    assert torch.equal(again.step(x, e, 0.6, 0.8, 0.8, 0.6, z), s.step(x, e, 0.6, 0.8, 0.8, 0.6, z))


def test_noise_source_is_not_a_sampler_flag():
    with pytest.raises(stomax.SamplerValueError, match="noise source"):
        stomax.sampler("stomax", rng="per_molecule")
    assert "rng" not in stomax.sampler("stomax").config()


def test_step_hook_returns_typed_output():
    from stomax.samplers import Coefficients, StepOutput

    x, e = torch.randn(2, 4, 3), torch.randn(2, 4, 3)
    out = plugins.hooks().step(state=loop.StepState(x), eps_hat=e, coeffs=Coefficients(0.6, 0.8, 0.8, 0.6),
                               noise=None, sampler=stomax.sampler("ddim"), history=None, denoise=None)
    assert isinstance(out, StepOutput)
    assert torch.allclose(out.x0_hat, (x - 0.8 * e) / 0.6) and torch.allclose(out.x_s, 0.8 * out.x0_hat + 0.6 * e)


# ------------------------------------------------------------------ registry and plugins

def test_groups_are_separate_and_lazy():
    """Asking for a sampler loads no adapter module (fresh interpreter)."""
    code = ("import sys, stomax; stomax.sampler('stomax'); "
            "print(sorted(m for m in sys.modules if m.startswith('stomax_adapters')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
    groups = {g for g in metadata.entry_points().groups if g.startswith("stomax")}
    if not groups:
        pytest.skip("stomax is not pip-installed here (no entry points)")
    assert {"stomax.samplers", "stomax.adapters"} <= groups


def test_misspelt_hook_is_refused():
    class Typo:
        @hookimpl
        def predict_esp(self, model, x_t, t, context):  # noqa: D401 - the typo under test
            return None

    with pytest.raises(AdapterError, match="predict_esp"):
        plugins.register(Typo(), name="typo-plugin")
    assert plugins.get_plugin_manager().get_plugin("typo-plugin") is None


def test_importing_an_adapter_changes_nothing_global():
    code = textwrap.dedent("""\
        import sys, torch
        before = (set(sys.modules), torch.load, torch.linspace)
        from mpl_toolkits.mplot3d import Axes3D
        had = hasattr(Axes3D, "w_xaxis")
        import stomax_adapters.edm, stomax_adapters.unigem, stomax_adapters.geobfn, stomax_adapters.embedded
        from stomax.plugins import adapters
        adapters()
        new = {m for m in set(sys.modules) - before[0] if not m.startswith(("stomax", "yaml", "pluggy"))}
        standins = sorted(m for m in new if getattr(sys.modules[m], "__stomax_standin__", False))
        print(standins, torch.load is before[1], torch.linspace is before[2], hasattr(Axes3D, "w_xaxis") == had)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[] True True True"


def _third_party_site(tmp_path: Path) -> Path:
    """A site folder holding an 'installed' third-party package: its module and a dist-info with
    the entry point, exactly what `pip install` of an outside package leaves behind."""
    site = tmp_path / "site"
    site.mkdir()
    shutil.copy(HERE / "thirdparty" / "toy_stomax_adapter.py", site)
    dist = site / "toy_stomax_adapter-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: toy-stomax-adapter\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text('[stomax.adapters]\ntoy = toy_stomax_adapter:ADAPTER\n')
    return site


def _toy_checkout(tmp_path: Path) -> Path:
    sys.path.insert(0, str(HERE / "thirdparty"))
    try:
        from toy_stomax_adapter import TOY_MODULE_SOURCE
    finally:
        sys.path.remove(str(HERE / "thirdparty"))
    repo = tmp_path / "toyrepo"
    (repo / "toydiff").mkdir(parents=True)
    (repo / "toydiff" / "__init__.py").write_text("")
    (repo / "toydiff" / "model.py").write_text(TOY_MODULE_SOURCE)
    (repo / "script.py").write_text(
        "import torch\nfrom toydiff.model import ToyDiffusion\ntorch.manual_seed(0)\n"
        "print(float(ToyDiffusion().sample(200, 4).var()))\n")
    for cmd in (["init", "-q"], ["add", "-A"], ["-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "toy"]):
        subprocess.run(["git", *cmd], cwd=repo, check=True)
    return repo


def test_third_party_adapter_patch_bench_and_list(tmp_path):
    site, repo = _third_party_site(tmp_path), _toy_checkout(tmp_path)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")])}

    def stomax_cli(*args, cwd=None):
        return subprocess.run([sys.executable, "-m", "stomax", *args], capture_output=True, text=True,
                              env=env, cwd=cwd)

    listed = stomax_cli("adapters")
    assert listed.returncode == 0 and "toy " in listed.stdout, listed.stderr
    native = subprocess.run([sys.executable, "script.py"], cwd=repo, capture_output=True, text=True, env=env)
    patched = stomax_cli("patch", "--repo", "toy", "--path", str(repo), "--sampler", "stomax")
    assert patched.returncode == 0, patched.stderr
    run = subprocess.run([sys.executable, "script.py"], cwd=repo, capture_output=True, text=True, env=env)
    assert run.returncode == 0, run.stderr
    assert "toy ToyDiffusion samples with stomax" in run.stderr
    assert float(run.stdout) != float(native.stdout)  # really another rule ...
    assert abs(float(run.stdout) - 1.0) < 0.25  # ... still sampling the right distribution
    assert stomax_cli("unpatch", "--path", str(repo)).returncode == 0
    git = subprocess.run(["git", "status", "--porcelain"], cwd=repo, capture_output=True, text=True)
    assert git.stdout == ""
    model = tmp_path / "toymodel"
    model.mkdir()
    (model / "config.json").write_text(json.dumps({"T": 20, "v": 1.0}))
    out = tmp_path / "bench"
    bench = stomax_cli("bench", "--model", f"toy:{model}", "--checkout", str(repo), "--samplers", "default,stomax",
                       "--steps", "10", "--n-samples", "6", "--no-data-row", "--out", str(out))
    assert bench.returncode == 0, bench.stderr
    rows = json.loads((out / "results.json").read_text())["rows"]
    assert [r["sampler"] for r in rows] == ["default", "stomax"] and all(r["n"] == 6 for r in rows)
    unknown = stomax_cli("bench", "--model", "nosuch:x", "--no-data-row")
    assert unknown.returncode != 0 and "no adapter named 'nosuch'" in unknown.stderr
    assert "toy" in unknown.stderr and "Traceback" not in unknown.stderr


# --------------------------------------------------------------------------------- layout

def test_import_from_the_parent_folder_of_a_clone_named_stomax(tmp_path):
    """A clone named `stomax` in the current folder must not shadow the installed package."""
    try:
        metadata.distribution("stomax")
    except metadata.PackageNotFoundError:
        pytest.skip("stomax is not pip-installed here")
    clone = tmp_path / "stomax"
    shutil.copytree(ROOT, clone, symlinks=True,
                    ignore=shutil.ignore_patterns(".git", "__pycache__", "*.pt", "fixtures", "docs", "*.egg-info"))
    (tmp_path / "script.py").write_text("import stomax\nprint(stomax.sampler('stomax').label(), stomax.__file__)\n")
    for cmd in ([sys.executable, "script.py"], [sys.executable, "-c", "import runpy; runpy.run_path('script.py')"]):
        out = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True)
        assert out.returncode == 0, out.stderr
        label, where = out.stdout.split()
        assert label == "stomax" and Path(where) == Path(stomax.__file__)
