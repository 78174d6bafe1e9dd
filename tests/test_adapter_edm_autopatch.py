"""``stomax patch / status / run / unpatch`` end to end on a copy of the EDM checkout.

A copy of ``$STOMAX_EDM_REPO`` (own git repo, in a temp dir) gets a tiny QM9 subset in the
places EDM reads (``qm9/temp/qm9/*.npz``, ``qm9/temp/qm9_smiles.pickle``; arrays
from ``stomax.data.qm9``) and a tiny random-weight model directory in the upstream format
(``args.pickle`` + ``generative_model_ema.npy``).  The checkout's own ``eval_analyze.py`` then
runs patched: its stderr shows the autopatch line and the adapter's step count
(``STOMAX_VERBOSE``); ``unpatch`` leaves the module byte-identical and ``git status`` as before.
"""
from __future__ import annotations

import hashlib
import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from stomax import compat
import upstream_models

pytestmark = pytest.mark.integration

SPECIES = (1, 6, 7, 8, 9)


def _git(root, *args):
    return subprocess.run(["git", "-c", "user.email=t@t", "-c", "user.name=t", *args], cwd=root,
                          check=True, capture_output=True, text=True).stdout


def _tiny_split(arrays: dict, n: int = 6) -> dict:
    """The first molecules of a split until every QM9 element occurs (EDM checks that each split
    holds all species), at least ``n``."""
    seen, keep = set(), []
    for i in range(len(arrays["num_atoms"])):
        new = set(int(z) for z in arrays["charges"][i] if z) - seen
        if new or len(keep) < n:
            keep.append(i)
            seen |= new
        if len(keep) >= n and seen >= set(SPECIES):
            break
    idx = np.array(keep)
    nmax = int(arrays["num_atoms"][idx].max())
    out = {}
    for k, v in arrays.items():
        v = v[idx]
        if k in ("charges", "positions"):
            v = v[:, :nmax]
        out[k] = v
    return out


def _cli(*args):
    """``stomax ARGS`` in this process (click's runner)."""
    from click.testing import CliRunner

    from stomax.cli import cli

    res = CliRunner().invoke(cli, list(args))
    assert res.exit_code == 0, f"stomax {' '.join(args)}: {res.output}{res.exception!r}"
    return res.output


def _stomax(*args, cwd=None, env=None):
    cmd = [sys.executable, "-c", "import sys; from stomax.cli import main; sys.exit(main())", *args]
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def checkout(tmp_path_factory):
    from conftest import upstream_repo

    src = upstream_repo("edm")
    import importlib.util

    if importlib.util.find_spec("imageio") is None:
        pytest.skip("EDM's eval_analyze.py imports imageio (an EDM requirement): pip install imageio")
    try:
        from stomax.data import qm9
        splits = {s: _tiny_split(qm9.edm_arrays(s)) for s in ("train", "valid", "test")}
    except Exception as exc:  # noqa: BLE001 - data are optional here
        pytest.skip(f"QM9 arrays unavailable ({type(exc).__name__}: {exc}); eval_analyze needs them")
    root = tmp_path_factory.mktemp("edm") / "edm"
    shutil.copytree(src, root, ignore=shutil.ignore_patterns(".git", "generated_samples", "outputs",
                                                             "__pycache__", "temp"))
    _git(root, "init", "-q")
    _git(root, "add", "-A")
    _git(root, "commit", "-qm", "upstream copy")
    (root / "qm9" / "temp" / "qm9").mkdir(parents=True)
    for s, arr in splits.items():
        np.savez(root / "qm9" / "temp" / "qm9" / f"{s}.npz", **arr)
    with open(root / "qm9" / "temp" / "qm9_smiles.pickle", "wb") as fh:
        pickle.dump(["C", "CC", "CO", "C=O", "N"], fh)  # novelty reference: any list of SMILES
    model_dir = root.parent / "model"
    args = upstream_models.tiny_args("edm", timesteps=40, batch_size=8)
    model, _, _ = upstream_models.build_model(root, args, seed=0)
    upstream_models.save_model_dir(model, args, model_dir)
    yield root, model_dir
    compat.forget_checkout(root)


def _env():
    env = dict(os.environ, STOMAX_VERBOSE="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    env.pop("STOMAX_PATCH", None)
    return env


def _eval(root, model_dir, prefix=()):
    cmd = [*prefix, sys.executable, "eval_analyze.py", "--model_path", str(model_dir), "--n_samples", "4",
           "--batch_size_gen", "4"]
    return subprocess.run(cmd, cwd=root, env=_env(), capture_output=True, text=True, timeout=300)


def test_patch_eval_analyze_unpatch(checkout):
    root, model_dir = checkout
    target = root / "equivariant_diffusion" / "en_diffusion.py"
    before = hashlib.sha256(target.read_bytes()).hexdigest()
    status_before = _git(root, "status", "--porcelain")

    _cli("patch", "--repo", "edm", "--path", str(root), "--sampler", "stomax", "--param", "n_steps=10")
    assert "stomax" in _cli("status", "--path", str(root))

    res = _eval(root, model_dir)
    log = res.stdout + res.stderr
    print("\n".join(l for l in log.splitlines() if l.startswith("stomax:") or "Validity" in l
                    or "mol_stable" in l or "Overview" in l))
    assert res.returncode == 0, log[-3000:]
    assert "stomax: edm EnVariationalDiffusion samples with stomax" in res.stderr
    assert "stomax: edm sampled 4 molecules, 10 steps with stomax on a 10-step lattice grid" in res.stderr
    # EDM's own log says which sampler produced its numbers
    assert "stomax: edm EnVariationalDiffusion samples with stomax" in (model_dir / "eval_log.txt").read_text()

    _cli("unpatch", "--path", str(root))
    assert hashlib.sha256(target.read_bytes()).hexdigest() == before
    assert _git(root, "status", "--porcelain") == status_before == ""


SAMPLE_SCRIPT = """
import pickle, sys, torch
from configs.datasets_config import get_dataset_info
from qm9.models import get_model
from qm9.sampling import sample
args = pickle.load(open(sys.argv[1] + '/args.pickle', 'rb'))
info = get_dataset_info(args.dataset, args.remove_h)
model, nodes_dist, _ = get_model(args, 'cpu', info, None)
model.load_state_dict(torch.load(sys.argv[1] + '/generative_model_ema.npy'))
one_hot, charges, x, node_mask = sample(args, 'cpu', model, info, nodesxsample=torch.tensor([5, 7]))
print('sampled', tuple(x.shape))
"""


def test_run_touches_nothing(checkout):
    """``stomax run`` patches one upstream command in memory (here: the checkout's own
    ``qm9.sampling.sample``); nothing on disk changes."""
    root, model_dir = checkout
    cmd = ["run", "--repo", "edm", "--sampler", "ddim", "--", "python", "-c", SAMPLE_SCRIPT, str(model_dir)]
    res = _stomax(*cmd, cwd=root, env=_env())
    assert res.returncode == 0, (res.stdout + res.stderr)[-3000:]
    assert "stomax: edm EnVariationalDiffusion samples with ddim" in res.stderr
    assert "stomax: edm sampled 2 molecules, 40 steps with ddim" in res.stderr
    assert "sampled (2, 29, 3)" in res.stdout
    assert _git(root, "status", "--porcelain") == ""
