"""stomax patch / unpatch / status / run on a stand-in checkout (git repo in a temp dir)."""
import os
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from stomax.cli import cli

HERE = Path(__file__).parent
from _fake_adapter import FAKE_MODULE_SOURCE  # noqa: E402

SCRIPT = "from fakerepo.model import FakeDiffusion\nprint(FakeDiffusion().sample(1)[0][0])\n"


@pytest.fixture
def env(monkeypatch):
    monkeypatch.setenv("STOMAX_PLUGINS", "_fake_adapter")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")]))
    from stomax import plugins

    plugins.get_plugin_manager(reload=True)
    yield
    monkeypatch.delenv("STOMAX_PLUGINS")
    plugins.get_plugin_manager(reload=True)


@pytest.fixture
def repo(tmp_path):
    root = tmp_path / "fake"
    (root / "fakerepo").mkdir(parents=True)
    (root / "fakerepo" / "__init__.py").write_text("")
    (root / "fakerepo" / "model.py").write_text(FAKE_MODULE_SOURCE)
    (root / "script.py").write_text(SCRIPT)
    subprocess.run(["git", "init", "-q"], cwd=root, check=True)
    subprocess.run(["git", "add", "."], cwd=root, check=True)
    subprocess.run(["git", "-c", "user.email=t@t", "-c", "user.name=t", "commit", "-qm", "init"], cwd=root, check=True)
    return root


def git_clean(root):
    out = subprocess.run(["git", "status", "--porcelain"], cwd=root, capture_output=True, text=True).stdout
    return [line for line in out.splitlines() if "__pycache__" not in line]


def script(root, *prefix):
    return subprocess.run([*prefix, sys.executable, "script.py"], cwd=root, capture_output=True, text=True)


def invoke(*args):
    return CliRunner().invoke(cli, list(args), catch_exceptions=False)


# the fake adapter is registered under --repo edm's choice list? No: use the python API for the
# repo name, and the CLI for the error paths that do not depend on it.
from stomax import checkout  # noqa: E402


def test_patch_script_then_unpatch_byte_identical(env, repo):
    before = (repo / "fakerepo/model.py").read_bytes()
    assert script(repo).stdout.strip() == "native"
    checkout.patch("fake", repo, "interp", {"p_prime": 0.25})
    assert checkout.status(repo)["sampler"] == "interp(p_prime=0.25)"
    res = script(repo)
    assert res.stdout.strip() == "interp(p_prime=0.25)", res.stderr
    assert "samples with interp(p_prime=0.25)" in res.stderr
    assert res.stderr.count("fake runtime on") == 1  # once, before the module's imports
    assert res.stderr.index("fake runtime on") < res.stderr.index("samples with")
    checkout.unpatch(repo)
    assert (repo / "fakerepo/model.py").read_bytes() == before
    assert git_clean(repo) == []
    assert script(repo).stdout.strip() == "native"
    assert checkout.status(repo) == {"path": str(repo.resolve()), "patched": False}


def test_patch_twice_and_unpatch_unpatched_are_errors(env, repo):
    from stomax.errors import PatchError

    with pytest.raises(PatchError, match="not patched"):
        checkout.unpatch(repo)
    checkout.patch("fake", repo, "stomax")
    patched = (repo / "fakerepo/model.py").read_bytes()
    with pytest.raises(PatchError, match="already patched"):
        checkout.patch("fake", repo, "ddim")
    assert (repo / "fakerepo/model.py").read_bytes() == patched
    checkout.unpatch(repo)
    assert git_clean(repo) == []


def test_not_that_repo_and_gone_patch_point_touch_nothing(env, repo, tmp_path):
    from stomax.errors import PatchError

    with pytest.raises(PatchError, match="does not look like"):
        checkout.patch("fake", tmp_path, "stomax")
    src = repo / "fakerepo/model.py"
    src.write_text(FAKE_MODULE_SOURCE.replace("def step_method", "def renamed_step"))
    changed = src.read_bytes()
    with pytest.raises(PatchError, match="no longer contains"):
        checkout.patch("fake", repo, "stomax")
    assert src.read_bytes() == changed and not (repo / ".stomax-patch").exists()


def test_bad_sampler_or_param_touches_nothing(env, repo):
    from stomax.errors import SamplerValueError, UnknownSamplerError

    with pytest.raises(UnknownSamplerError):
        checkout.patch("fake", repo, "stomx")
    with pytest.raises(SamplerValueError, match="unknown parameter"):
        checkout.patch("fake", repo, "stomax", {"p_prime": 1})
    with pytest.raises(SamplerValueError, match="p_prime"):
        checkout.patch("fake", repo, "interp", {"p_prime": 3})
    assert git_clean(repo) == []


def test_edited_file_needs_force(env, repo):
    from stomax.errors import PatchError

    checkout.patch("fake", repo, "stomax")
    src = repo / "fakerepo/model.py"
    src.write_text(src.read_text() + "\n# user edit\n")
    with pytest.raises(PatchError, match="changed since"):
        checkout.unpatch(repo)
    checkout.unpatch(repo, force=True)
    assert src.read_text() == FAKE_MODULE_SOURCE
    assert (repo / "fakerepo/model.py.stomax-edited").exists()


def test_run_patches_one_command_only(env, repo, capfd):
    code = checkout.run("fake", "stomax", {"n_steps": 3}, ["python", "script.py"], cwd=repo)
    out = capfd.readouterr()
    assert code == 0 and out.out.strip() == "stomax", out.err
    assert "samples with stomax options={'n_steps': 3}" in out.err
    assert out.err.count("fake runtime on") == 1
    assert git_clean(repo) == [] and not (repo / ".stomax-patch").exists()
    assert script(repo).stdout.strip() == "native"
    out = subprocess.run([sys.executable, "-m", "stomax", "run", "--repo", "edm", "--sampler", "stomx", "--",
                          "python", "script.py"], cwd=repo, capture_output=True, text=True)
    assert out.returncode != 0 and "unknown sampler 'stomx'" in out.stderr


def test_cli_status_and_errors(env, repo, tmp_path):
    r = invoke("status", "--path", str(repo))
    assert "not patched" in r.output
    r = CliRunner().invoke(cli, ["unpatch", "--path", str(repo)])
    assert r.exit_code != 0 and "not patched" in r.output
    r = CliRunner().invoke(cli, ["patch", "--repo", "edm", "--path", str(tmp_path), "--sampler", "stomax"])
    assert r.exit_code != 0 and "Error" in r.output
