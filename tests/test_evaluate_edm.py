"""Agreement with EDM's own evaluation code, molecule by molecule.

Needs an EDM checkout (ehoogeboom/e3_diffusion_for_molecules) in
STOMAX_EDM_REPO; skipped (with that reason) otherwise.  Set
STOMAX_EDM_AGREEMENT_N to compare more molecules (default 300 per setting).
"""
from __future__ import annotations

import os
import pickle
import sys
import warnings

import numpy as np
import pytest

EDM = os.environ.get("STOMAX_EDM_REPO")
pytestmark = [
    pytest.mark.integration,
    pytest.mark.skipif(not EDM, reason="STOMAX_EDM_REPO not set: no EDM checkout to compare against"),
]
N_PER_SETTING = int(os.environ.get("STOMAX_EDM_AGREEMENT_N", "300"))
NOISE_LEVELS = (0.0, 0.01, 0.03, 0.1, 0.3)  # Angstrom, Gaussian on every coordinate


@pytest.fixture(scope="module")
def edm():
    # import EDM's qm9/configs from *this* checkout even if another fork's were imported before
    from stomax import compat

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        analyze, rdkit_functions, bond_analyze, datasets_config = compat.import_checkout(
            EDM, ["qm9.analyze", "qm9.rdkit_functions", "qm9.bond_analyze", "configs.datasets_config"])
    yield analyze, rdkit_functions, bond_analyze, datasets_config.get_dataset_info
    compat.forget_checkout(EDM)


def _edm_per_molecule(edm, P, T, mask, dataset_info):
    """EDM's check_stability and compute_validity, one molecule at a time."""
    import torch

    analyze, rdkit_functions, *_ = edm
    metrics = rdkit_functions.BasicMolecularMetrics(dataset_info, dataset_smiles_list=[])
    out = []
    for m in range(len(P)):
        idx = np.nonzero(mask[m])[0]
        pos = torch.from_numpy(np.ascontiguousarray(P[m, idx]))
        at = torch.from_numpy(T[m, idx].astype(np.int64))
        stable, n_stable, n = analyze.check_stability(pos, at, dataset_info)
        valid, _ = metrics.compute_validity([(pos, at)])
        out.append((bool(stable), int(n_stable), len(valid) == 1, valid[0] if valid else None))
    return out


def _molecules(n, noise, seed, split="train"):
    from stomax.data.qm9 import load_split

    d = load_split(split)
    rng = np.random.default_rng(seed)
    rows = rng.choice(len(d["index"]), size=n, replace=False)
    P = d["positions"][rows].copy()
    if noise:
        P = (P + rng.normal(scale=noise, size=P.shape)).astype(np.float32)
    return P, d["atom_types"][rows], d["node_mask"][rows]


def _compare(edm, P, T, mask, dataset):
    from stomax.evaluate import evaluate

    info = edm[3](dataset, False)
    ref = _edm_per_molecule(edm, P, T, mask, info)
    rep = evaluate(P, T, mask, dataset=dataset)
    bad = {"stable": 0, "n_stable": 0, "valid": 0, "smiles": 0}
    for (st, ns, va, smi), r in zip(ref, rep.molecules):
        bad["stable"] += st != r.stable
        bad["n_stable"] += ns != r.n_stable_atoms
        bad["valid"] += va != r.valid
        bad["smiles"] += va and smi != r.smiles
    stats = {"n": len(ref), "edm_stable": sum(x[0] for x in ref), "edm_valid": sum(x[2] for x in ref)}
    print(f"\n[{dataset}] {stats} disagreements {bad}")
    return bad, stats


@pytest.mark.parametrize("noise", NOISE_LEVELS)
def test_qm9_molecule_by_molecule(edm, noise):
    P, T, mask = _molecules(N_PER_SETTING, noise, seed=int(noise * 1000) + 1)
    bad, stats = _compare(edm, P, T, mask, "qm9")
    assert bad == {"stable": 0, "n_stable": 0, "valid": 0, "smiles": 0}
    # the perturbed sets must actually exercise both outcomes
    if noise in (0.01, 0.03):
        assert 0 < stats["edm_stable"] < stats["n"]
    if noise in (0.03, 0.1, 0.3):
        assert 0 < stats["edm_valid"] < stats["n"]


@pytest.mark.parametrize("noise", (0.0, 0.1))
def test_geom_tables_molecule_by_molecule(edm, noise):
    """GEOM setting: QM9 molecules re-encoded in EDM's 16-element GEOM decoder,
    with some heavy atoms swapped for S / Cl / P / Br / B / Si so that the GEOM
    tables (single bonds for RDKit, full orders for stability) are exercised."""
    from stomax.evaluate.tables import GEOM_DECODER, QM9_DECODER

    P, T, mask = _molecules(N_PER_SETTING, noise, seed=7 + int(noise * 100))
    lut = np.array([GEOM_DECODER.index(s) for s in QM9_DECODER])
    G = lut[T]
    rng = np.random.default_rng(3)
    heavy = (T > 0) & mask
    swap = heavy & (rng.random(T.shape) < 0.15)
    extra = np.array([GEOM_DECODER.index(s) for s in ("S", "Cl", "P", "Br", "B", "Si", "I")])
    G = np.where(swap, rng.choice(extra, size=T.shape), G)
    bad, _ = _compare(edm, P, G, mask, "geom")
    assert bad == {"stable": 0, "n_stable": 0, "valid": 0, "smiles": 0}


def test_aggregate_and_novelty_via_edm_entry_point(edm, tmp_path, monkeypatch):
    """EDM's analyze_stability_for_molecules on EDM-format tensors (one_hot, x,
    node_mask (M,N,1)) vs stomax.evaluate.evaluate_edm; EDM reads its training
    SMILES from qm9/temp/qm9_smiles.pickle relative to the working directory,
    which we write in the form `stomax data qm9 --edm-layout` writes."""
    import torch
    from stomax.evaluate import evaluate_edm

    analyze = edm[0]
    P, T, mask = _molecules(N_PER_SETTING, 0.05, seed=11, split="test")
    ref_P, ref_T, ref_mask = _molecules(200, 0.0, seed=12, split="test")
    from stomax.evaluate import evaluate

    ref_smiles = [m.full_smiles for m in evaluate(ref_P, ref_T, ref_mask).molecules if m.full_smiles]
    (tmp_path / "qm9" / "temp").mkdir(parents=True)
    with open(tmp_path / "qm9" / "temp" / "qm9_smiles.pickle", "wb") as f:
        pickle.dump(ref_smiles, f)
    # Make part of the sample set overlap the reference, so novelty < 1.
    P[:50], T[:50], mask[:50] = ref_P[:50], ref_T[:50], ref_mask[:50]
    one_hot = torch.nn.functional.one_hot(torch.from_numpy(T), 5).float() * torch.from_numpy(mask)[..., None]
    mols = {"one_hot": one_hot, "x": torch.from_numpy(P), "node_mask": torch.from_numpy(mask)[..., None].float()}
    monkeypatch.chdir(tmp_path)
    stab, (rd, _unique) = analyze.analyze_stability_for_molecules(mols, edm[3]("qm9", False))
    rep = evaluate_edm(mols, dataset="qm9", reference_smiles=ref_smiles)
    m = rep.metrics
    print("\nEDM:", stab, rd, "\nstomax:", {k: m[k] for k in ("atom_stability", "mol_stability", "validity", "uniqueness", "novelty")})
    assert m["atom_stability"] == pytest.approx(stab["atm_stable"], abs=1e-12)
    assert m["mol_stability"] == pytest.approx(stab["mol_stable"], abs=1e-12)
    assert m["validity"] == pytest.approx(rd[0], abs=1e-12)
    assert m["uniqueness"] == pytest.approx(rd[1], abs=1e-12)
    assert m["novelty"] == pytest.approx(rd[2], abs=1e-12)
    assert m["novelty"] < 1.0


def test_tables_match_edm(edm):
    """Our transcribed bond-length table equals EDM's (as unordered pairs)."""
    from stomax.evaluate import tables

    ba = edm[2]
    for order, theirs in enumerate((ba.bonds1, ba.bonds2, ba.bonds3)):
        pairs = {frozenset((a, b)): float(v) for a in theirs for b, v in theirs[a].items()}
        assert pairs == tables.BOND_LENGTHS_PM[order]
    assert (ba.margin1, ba.margin2, ba.margin3) == tables.MARGINS_PM
    allowed = {k: tuple(v) if isinstance(v, list) else (v,) for k, v in ba.allowed_bonds.items()}
    assert allowed == tables.ALLOWED_VALENCE
