"""Regenerate the small QM9 test fixtures in tests/fixtures/ (never hand-edit them).

    STOMAX_EDM_REPO=/path/to/e3_diffusion_for_molecules python benchmarks/make_fixtures.py

Writes
  qm9_sample.npz            300 QM9 test-split molecules: 100 as is, 100 with
                            0.03 A and 100 with 0.1 A Gaussian noise (float32)
  qm9_sample.xyz / .sdf     the first 20 unperturbed ones, as XYZ / SDF
  qm9_edm_reference.json    EDM's own per-molecule results on qm9_sample.npz
                            (check_stability + BasicMolecularMetrics.compute_validity),
                            so CI can check agreement without an EDM checkout.
"""
from __future__ import annotations

import json
import os
import pathlib
import sys
import warnings

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
OUT = ROOT / "tests" / "fixtures"
sys.path.insert(0, str(ROOT))


def make_sample():
    from stomax.data.qm9 import load_split

    d = load_split("test")
    rng = np.random.default_rng(0)
    rows = np.sort(rng.choice(len(d["index"]), size=300, replace=False))
    P = d["positions"][rows].copy()
    noise = np.repeat([0.0, 0.03, 0.1], 100).astype(np.float32)
    P = (P + rng.normal(size=P.shape) * noise[:, None, None]).astype(np.float32)
    P[~d["node_mask"][rows]] = 0
    return {"positions": P, "atom_types": d["atom_types"][rows].astype(np.int8),
            "node_mask": d["node_mask"][rows], "charges": d["charges"][rows].astype(np.int8),
            "index": d["index"][rows], "noise": noise}


def edm_reference(s):
    import torch

    repo = os.environ.get("STOMAX_EDM_REPO")
    if not repo:
        return None
    from stomax.compat import git_commit, import_checkout

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        analyze, rdkit_functions, datasets_config = import_checkout(
            repo, ["qm9.analyze", "qm9.rdkit_functions", "configs.datasets_config"])
    info = datasets_config.get_dataset_info("qm9", False)
    metrics = rdkit_functions.BasicMolecularMetrics(info, dataset_smiles_list=[])
    out = []
    for m in range(len(s["positions"])):
        idx = np.nonzero(s["node_mask"][m])[0]
        pos = torch.from_numpy(np.ascontiguousarray(s["positions"][m, idx]))
        at = torch.from_numpy(s["atom_types"][m, idx].astype(np.int64))
        stable, n_stable, n = analyze.check_stability(pos, at, info)
        valid, _ = metrics.compute_validity([(pos, at)])
        out.append({"stable": bool(stable), "n_stable_atoms": int(n_stable), "n_atoms": int(n),
                    "valid": len(valid) == 1, "smiles": valid[0] if valid else None})
    return {"edm_commit": git_commit(repo) or "unknown", "molecules": out}


def main():
    from stomax.evaluate.io import write_sdf, write_xyz

    OUT.mkdir(parents=True, exist_ok=True)
    s = make_sample()
    np.savez_compressed(OUT / "qm9_sample.npz", **s)
    write_xyz(OUT / "qm9_sample.xyz", s["positions"][:20], s["atom_types"][:20], s["node_mask"][:20])
    write_sdf(OUT / "qm9_sample.sdf", s["positions"][:20], s["atom_types"][:20], s["node_mask"][:20])
    ref = edm_reference(s)
    if ref is None:
        print("STOMAX_EDM_REPO not set: qm9_edm_reference.json left as is", file=sys.stderr)
    else:
        (OUT / "qm9_edm_reference.json").write_text(json.dumps(ref, indent=0))
    for f in sorted(OUT.glob("qm9_*")):
        print(f"{f.stat().st_size:9d}  {f.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
