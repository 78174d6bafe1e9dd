"""``stomax demo-model`` and the README's demo walk-through.

The walk-through test runs the README's fenced block (the one after the ``demo walk-through``
marker) with bash, as written, on a fresh clone of ``$STOMAX_EDM_REPO`` (a copy made a git
repository when the checkout is not one), in a fresh work directory: QM9 files, demo model,
``stomax patch``, the checkout's own ``eval_analyze.py`` (the banner must show), ``stomax
unpatch``, and ``git status`` must print nothing."""
from __future__ import annotations

import os
import pickle
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from conftest import upstream_repo

README = Path(__file__).resolve().parents[1] / "README.md"


def _walkthrough_block(marker: str = "demo walk-through") -> str:
    text = README.read_text()
    m = re.search(r"<!-- " + marker + r"[^>]*-->\s*```bash\n(.*?)```", text, re.S)
    assert m, f"README.md lost its {marker} block"
    return m.group(1)


def edm_script_requirements() -> list[str]:
    """The packages the README says EDM's scripts import beyond stomax (`pip install ...`)."""
    m = re.search(r"<!-- edm script requirements[^>]*-->\s*`pip install ([^`]+)`", README.read_text())
    assert m, "README.md lost its list of what EDM's scripts import beyond stomax"
    return m.group(1).split()


#: import names of what stomax itself installs (pyproject.toml's dependencies)
STOMAX_IMPORTS = {"torch", "numpy", "pluggy", "click", "rdkit", "tqdm", "matplotlib", "mpl_toolkits", "qm9pack"}


def script_imports(root: Path, script: str) -> set[str]:
    """Third-party top-level modules imported at module level by ``script`` and every checkout
    module it reaches that way (what running it needs installed)."""
    import ast
    import warnings

    def local(name: str) -> Path | None:
        for p in (root / (name.replace(".", "/") + ".py"), root / name.replace(".", "/") / "__init__.py"):
            if p.exists():
                return p
        return (root / name.split(".")[0]).is_dir() or None

    seen, out, todo = set(), set(), [root / script]
    while todo:
        f = todo.pop()
        if f in seen:
            continue
        seen.add(f)
        with warnings.catch_warnings():  # upstream's invalid escape sequences are not ours to report
            warnings.simplefilter("ignore")
            tree = ast.parse(f.read_text())
        for node in tree.body:  # module level only: lazy imports run on demand
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            else:
                continue
            for name in names:
                hit = local(name)
                if isinstance(hit, Path):
                    todo.append(hit)
                elif hit is None and name.split(".")[0] not in sys.stdlib_module_names:
                    out.add(name.split(".")[0])
    return out


@pytest.mark.integration
def test_readme_names_exactly_what_edms_eval_script_imports_beyond_stomax():
    needed = script_imports(upstream_repo("edm"), "eval_analyze.py") - STOMAX_IMPORTS
    assert sorted(needed) == sorted(edm_script_requirements())


def _git(root, *args):
    return subprocess.run(["git", "-c", "user.email=t@t", "-c", "user.name=t", *args], cwd=root, check=True,
                          capture_output=True, text=True).stdout


def _fresh_clone(src: Path, dst: Path) -> Path:
    if (src / ".git").exists():
        subprocess.run(["git", "clone", "-q", str(src), str(dst)], check=True, capture_output=True)
    else:
        shutil.copytree(src, dst, ignore=shutil.ignore_patterns("__pycache__"))
        _git(dst, "init", "-q")
        _git(dst, "add", "-A")
        _git(dst, "commit", "-qm", "upstream copy")
    return dst


def _run_block(marker: str, cwd: Path, env: dict, show=("stomax:", "wrote", "patched", "restored")):
    """Run the README block after ``marker`` with bash, as written, in ``cwd``; ``stomax`` and
    ``python`` are this interpreter's (a console script may belong to another install).  Prints
    the lines starting with ``show``; returns ``(completed process, stdout + stderr)``."""
    env = dict(env, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    env.pop("STOMAX_PATCH", None)
    script = f'set -euo pipefail\nstomax() {{ "{sys.executable}" -m stomax "$@"; }}\n' \
        f'python() {{ "{sys.executable}" "$@"; }}\n' + _walkthrough_block(marker)
    res = subprocess.run(["bash", "-c", script], cwd=cwd, env=env, capture_output=True, text=True, timeout=900)
    out = res.stdout + res.stderr
    print("\n".join(ln for ln in out.splitlines() if ln.startswith(tuple(show))))
    return res, out


@pytest.mark.integration
@pytest.mark.slow
def test_readme_demo_walkthrough_on_a_fresh_edm_clone(tmp_path):
    import importlib.util

    missing = [m for m in edm_script_requirements() if importlib.util.find_spec(m) is None]
    if missing:
        pytest.skip(f"EDM's eval_analyze.py needs {', '.join(missing)} (README: pip install "
                    f"{' '.join(edm_script_requirements())})")
    src = upstream_repo("edm")
    clone = _fresh_clone(src, tmp_path / "edm")
    assert _git(clone, "status", "--porcelain") == ""
    res, out = _run_block("demo walk-through", tmp_path, dict(os.environ, STOMAX_EDM_REPO=str(clone)),
                          ("stomax:", "wrote", "patched", "restored", "Overview"))
    assert res.returncode == 0, out[-4000:]
    assert "stomax: edm EnVariationalDiffusion samples with stomax" in res.stderr
    assert "wrote a edm demo model (20,690 parameters, trained 100 steps" in res.stdout
    assert re.search(r"Overview: val nll \S+ test nll \S+ \{'mol_stable'", res.stdout)
    assert "restored" in res.stdout
    model = tmp_path / "demo" / "outputs" / "demo"
    assert sorted(p.name for p in model.iterdir()) == ["args.pickle", "eval_log.txt", "generative_model.npy",
                                                       "generative_model_ema.npy"]
    # the last command of the block, `git status --short`, printed nothing; and it is clean now
    assert res.stdout.rstrip().splitlines()[-1].startswith("restored")
    assert _git(clone, "status", "--porcelain") == ""


def test_demo_model_refuses_what_it_cannot_build(tmp_path):
    from stomax.demo import demo_command

    r = CliRunner().invoke(demo_command, ["--repo", "edm", "--checkout", str(tmp_path), "--out", str(tmp_path / "m")])
    assert r.exit_code != 0 and "not an EDM checkout (no equivariant_diffusion/en_diffusion.py)" in r.output
    assert "Traceback" not in r.output and not (tmp_path / "m").exists()
    fake = tmp_path / "unigem" / "equivariant_diffusion"
    fake.mkdir(parents=True)
    (fake / "en_diffusion.py").write_text("")
    r = CliRunner().invoke(demo_command, ["--repo", "unigem", "--checkout", str(tmp_path / "unigem"),
                                          "--out", str(tmp_path / "m"), "--train-steps", "5"])
    assert r.exit_code != 0 and "brief training is implemented for EDM" in r.output
    r = CliRunner().invoke(demo_command, ["--repo", "unigem", "--checkout", str(tmp_path / "unigem"),
                                          "--out", str(tmp_path / "m"), "--conditioning", "alpha"])
    assert r.exit_code != 0 and "conditional demo models are built for edm, not unigem" in r.output
    r = CliRunner().invoke(demo_command, ["--classifier", "alpha", "--repo", "geobfn", "--checkout", str(tmp_path),
                                          "--out", str(tmp_path / "m")])
    assert r.exit_code != 0 and "--classifier writes an EDM property classifier" in r.output
    r = CliRunner().invoke(demo_command, ["--classifier", "alpha", "--checkout", str(tmp_path),
                                          "--out", str(tmp_path / "m")])
    assert r.exit_code != 0 and "not an EDM checkout (no qm9/property_prediction/main_qm9_prop.py)" in r.output
    r = CliRunner().invoke(demo_command, ["--out", str(tmp_path / "m")])
    assert r.exit_code != 0 and "--repo is needed" in r.output
    assert "Traceback" not in r.output and not (tmp_path / "m").exists()
    r = CliRunner().invoke(demo_command, ["--repo", "edm", "--out", str(tmp_path / "m")],
                           env={"STOMAX_EDM_REPO": ""})
    assert r.exit_code != 0 and "--checkout DIR is needed (or set STOMAX_EDM_REPO)" in r.output


@pytest.mark.integration
def test_demo_model_loads_in_the_upstream_layout(tmp_path):
    """Random weights (no training): the files eval_analyze.py loads, with its own names."""
    import torch
    from stomax.demo import write_demo_model

    src = upstream_repo("edm")
    res = write_demo_model("edm", src, tmp_path / "m", train_steps=0, progress=False)
    assert res["files"] == ["args.pickle", "generative_model.npy", "generative_model_ema.npy"]
    with open(tmp_path / "m" / "args.pickle", "rb") as fh:
        args = pickle.load(fh)
    assert args.nf == 32 and args.n_layers == 2 and args.filter_n_atoms == 9 and args.datadir == "qm9/temp"
    state = torch.load(tmp_path / "m" / "generative_model_ema.npy", weights_only=True)
    assert sum(v.numel() for v in state.values() if v.is_floating_point()) >= res["parameters"]
    from stomax.compat import forget_checkout

    forget_checkout(src)


@pytest.mark.integration
def test_geobfn_demo_model_loads_and_samples_through_the_adapter(tmp_path):
    """The GeoBFN demo layout (Lightning checkpoint + config.yaml under logs/<LOGNAME>_geobfn/EXP,
    and the checkout's config with the demo's network size) is what stomax's geobfn adapter loads."""
    import torch
    from stomax.demo import write_demo_model
    from stomax_adapters.geobfn import ADAPTER

    src = upstream_repo("geobfn")
    res = write_demo_model("geobfn", src, tmp_path, nf=16, n_layers=2)
    assert res["checkpoint"] == tmp_path / "logs" / f"{os.environ.get('LOGNAME', '')}_geobfn" / "demo" / "checkpoints" / "last.ckpt"
    cfg = res["config_file"].read_text()
    assert re.search(r"(?m)^\s*hidden_nf:\s*16\s*$", cfg) and re.search(r"(?m)^\s*n_layers:\s*2\s*$", cfg)
    state = torch.load(res["checkpoint"], weights_only=True)["state_dict"]
    assert state and all(k.startswith("dynamics.") for k in state)
    model = ADAPTER.load_model(res["out"], src)
    import stomax

    mols = ADAPTER.sample_molecules(model, 4, stomax.sampler("stomax"), n_steps=10, seed=0)
    assert mols["positions"].shape[0] == 4 and torch.isfinite(torch.as_tensor(mols["positions"])).all()


@pytest.mark.integration
@pytest.mark.slow
def test_readme_geobfn_walkthrough_with_geobfns_own_script(tmp_path):
    """The README's GeoBFN block, as written, on a fresh clone: GeoBFN's own geobfn_train.py
    --test samples the demo model with StoMax (banner), and unpatch leaves the clone clean."""
    import importlib.util

    missing = [m for m in ("pytorch_lightning", "torch_geometric", "torchdiffeq", "absl", "wandb")
               if importlib.util.find_spec(m) is None]
    if missing:
        pytest.skip(f"GeoBFN's own script needs {', '.join(missing)} (pip install pytorch_lightning "
                    "torch_geometric torchdiffeq absl-py wandb)")
    clone = _fresh_clone(upstream_repo("geobfn"), tmp_path / "GeoBFN")
    env = dict(os.environ, STOMAX_GEOBFN_REPO=str(clone), WANDB_MODE="offline", WANDB_SILENT="true")
    res, out = _run_block("geobfn demo walk-through", tmp_path, env)
    assert res.returncode == 0, out[-4000:]
    assert "stomax: geobfn bfn4MolEGNN samples with stomax" in res.stderr
    assert "atm_stable" in out and "restored" in res.stdout
    assert res.stdout.rstrip().splitlines()[-1].startswith("restored")
    assert _git(clone, "status", "--porcelain") == ""


@pytest.mark.integration
@pytest.mark.slow
def test_readme_conditional_walkthrough_with_edms_own_eval_conditional(tmp_path):
    """The README's conditional block, as written, on a fresh clone: a demo model conditioned
    on alpha and a demo alpha classifier, `stomax patch`, EDM's own eval_conditional_qm9.py
    (--task edm) samples with StoMax (banner) and prints the classifier's MAE, and unpatch leaves
    the clone clean."""
    clone = _fresh_clone(upstream_repo("edm"), tmp_path / "edm")
    res, out = _run_block("conditional demo walk-through", tmp_path, dict(os.environ, STOMAX_EDM_REPO=str(clone)),
                          ("stomax:", "wrote", "patched", "restored", "Loss classifier"))
    assert res.returncode == 0, out[-4000:]
    assert "stomax: edm EnVariationalDiffusion samples with stomax" in res.stderr
    assert "wrote a edm demo model (conditioned on alpha, " in res.stdout
    assert "wrote an edm alpha property classifier (" in res.stdout
    mae = re.search(r"Loss classifier on Generated samples: (\S+)", res.stdout)
    assert mae and float(mae.group(1)) > 0
    work = tmp_path / "cond-demo" / "outputs"
    assert sorted(p.name for p in (work / "class_alpha").iterdir()) == ["args.pickle", "best_checkpoint.npy"]
    with open(work / "cond_alpha" / "args.pickle", "rb") as fh:
        args = pickle.load(fh)
    assert args.conditioning == ["alpha"] and args.dataset == "qm9_second_half" and args.context_node_nf == 1
    assert res.stdout.rstrip().splitlines()[-1].startswith("restored")
    assert _git(clone, "status", "--porcelain") == ""

