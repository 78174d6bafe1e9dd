"""Molecules a person can look at: SDF with the evaluator's bonds and verdicts, PNG grid."""
from __future__ import annotations

import pathlib

import numpy as np
import pytest
from click.testing import CliRunner

from stomax.evaluate import evaluate
from stomax.evaluate.export import report_mols, write_png, write_sdf
from stomax.evaluate.tables import QM9_DECODER

FIX = pathlib.Path(__file__).parent / "fixtures"


@pytest.fixture(scope="module")
def arrays():
    with np.load(FIX / "qm9_sample.npz") as f:
        P, T, M = (f[k][:80].copy() for k in ("positions", "atom_types", "node_mask"))
    P[3, 0] = np.nan  # a broken molecule and an unknown element: still one record each
    T[4, 1] = 7
    # shuffle padding into the middle of a row: atom indices are over the masked atoms
    P[5], T[5], M[5] = P[5][::-1].copy(), T[5][::-1].copy(), M[5][::-1].copy()
    return P, T, M


def _bond_set(rows):
    return {(min(i, j), max(i, j), o) for i, j, o in rows}


def test_sdf_round_trip_same_atoms_bonds_and_verdicts(tmp_path, arrays):
    from rdkit import Chem

    P, T, M = arrays
    rep = evaluate(P, T, M)
    path = tmp_path / "mols.sdf"
    assert write_sdf(path, rep, P, T, M) == len(P)
    back = list(Chem.SDMolSupplier(str(path), sanitize=False, removeHs=False))
    assert len(back) == len(P) and all(m is not None for m in back)
    n_bonds = 0
    for k, (mol, rec) in enumerate(zip(back, rep.molecules)):
        idx = np.nonzero(M[k])[0]
        z = [Chem.Atom(QM9_DECODER[t]).GetAtomicNum() if 0 <= t < len(QM9_DECODER) else 0 for t in T[k, idx]]
        assert [a.GetAtomicNum() for a in mol.GetAtoms()] == z  # an unknown element: a dummy atom
        if k != 3:
            np.testing.assert_allclose(mol.GetConformer().GetPositions(), P[k, idx], atol=1e-4)
        rows = rep.bonds[rep.bonds[:, 0] == k][:, 1:4].tolist()
        got = [(b.GetBeginAtomIdx(), b.GetEndAtomIdx(), int(b.GetBondTypeAsDouble())) for b in mol.GetBonds()]
        assert _bond_set(got) == _bond_set(rows) and len(got) == len(rows)
        n_bonds += len(got)
        assert mol.GetIntProp("stomax_index") == k
        assert mol.GetIntProp("stomax_stable") == int(rec.stable)
        assert mol.GetIntProp("stomax_valid") == int(rec.valid)
        assert mol.GetIntProp("stomax_n_stable_atoms") == rec.n_stable_atoms
        smi = mol.GetProp("stomax_smiles")  # RDKit canonical, no explicit hydrogens
        assert "[H]" not in smi and smi == (Chem.MolToSmiles(Chem.MolFromSmiles(rec.smiles)) if rec.smiles else "")
        assert mol.HasProp("stomax_reason") == bool(rec.reason)
        bad = mol.GetProp("stomax_unstable_atoms").split() if mol.HasProp("stomax_unstable_atoms") else []
        assert len(bad) == rec.n_atoms - rec.n_stable_atoms
    assert n_bonds > 500
    assert "non-finite" in back[3].GetProp("stomax_reason")
    assert "unknown element" in back[4].GetProp("stomax_reason")
    # the evaluator reads its own SDF back to the same verdicts (bonds re-perceived from coordinates)
    from stomax.evaluate import evaluate_file

    again = evaluate_file(path)
    keep = [k for k in range(len(P)) if k not in (3, 4)]
    assert [again.molecules[k].stable for k in keep] == [rep.molecules[k].stable for k in keep]


def test_revisited_sdf_carries_charges_and_aromatic_bonds(tmp_path):
    from rdkit import Chem

    ang = np.arange(6) * np.pi / 3
    c = np.stack([1.395 * np.cos(ang), 1.395 * np.sin(ang), np.zeros(6)], 1)
    h = np.stack([2.48 * np.cos(ang), 2.48 * np.sin(ang), np.zeros(6)], 1)
    P = np.concatenate([c, h])[None]
    T = np.array([[1] * 6 + [0] * 6])
    nh4 = np.array([[0, 0, 0], [0.59, 0.59, 0.59], [-0.59, -0.59, 0.59], [-0.59, 0.59, -0.59], [0.59, -0.59, -0.59]])
    P2 = np.zeros((2, 12, 3))
    P2[0], P2[1, :5] = P[0], nh4
    T2 = np.zeros((2, 12), dtype=np.int64)
    T2[0], T2[1, :5] = T[0], [2, 0, 0, 0, 0]
    M2 = np.zeros((2, 12), bool)
    M2[0], M2[1, :5] = True, True
    FC = np.zeros((2, 12), dtype=np.int64)
    FC[1, 0] = 1
    rep = evaluate(P2, T2, M2, protocol="revisited", formal_charges=FC)
    assert [m.stable for m in rep.molecules] == [True, True]
    write_sdf(tmp_path / "r.sdf", rep, P2, T2, M2, FC)
    benzene, ammonium = Chem.SDMolSupplier(str(tmp_path / "r.sdf"), sanitize=False, removeHs=False)
    # the bonds the rule counts as aromatic are aromatic in the file (what the reference reads)
    assert sum(b.GetBondType() == Chem.BondType.AROMATIC for b in benzene.GetBonds()) == 6
    assert ammonium.GetAtomWithIdx(0).GetFormalCharge() == 1
    assert all(b.GetBondType() == Chem.BondType.SINGLE for b in ammonium.GetBonds())
    kekule = next(report_mols(rep, P2, T2, M2, FC))
    assert sum(b.GetBondType() == Chem.BondType.AROMATIC for b in kekule.GetBonds()) == 0


def test_png_grid(tmp_path, arrays):
    from PIL import Image

    P, T, M = arrays
    rep = evaluate(P, T, M)
    assert write_png(tmp_path / "g.png", rep, P, T, M, n=8, per_row=4, size=200) == 8
    with Image.open(tmp_path / "g.png") as im:
        assert im.size == (800, 400)
        px = np.asarray(im.convert("L"))
    assert px.min() < 100 < px.max()  # something is drawn on the white background


def test_eval_cli_writes_sdf_and_png(tmp_path):
    from rdkit import Chem
    from stomax.evaluate.cli import eval_command

    sdf, png = tmp_path / "o.sdf", tmp_path / "o.png"
    res = CliRunner().invoke(eval_command, [str(FIX / "qm9_sample.npz"), str(FIX / "qm9_sample.xyz"),
                                            "--sdf", str(sdf), "--png", str(png), "--png-molecules", "6"])
    assert res.exit_code == 0, res.output
    n = sum(1 for _ in Chem.SDMolSupplier(str(sdf), sanitize=False, removeHs=False))
    assert n == int(res.output.split("molecules=")[1].split()[0])
    assert png.stat().st_size > 1000 and "drew the first 6 molecules" in res.output


def test_report_without_bonds_is_refused_clearly(arrays):
    from stomax.evaluate import Report

    P, T, M = arrays
    rep = Report.from_dict(evaluate(P[:2], T[:2], M[:2]).to_dict(molecules=True))
    with pytest.raises(ValueError, match="evaluate the molecules again"):
        next(report_mols(rep, P[:2], T[:2], M[:2]))


def test_png_draws_a_molecule_whose_highlight_rdkit_cannot_draw(tmp_path):
    """A sampled molecule (a barely trained model's) on which RDKit's grid drawing fails when its
    unstable atoms are highlighted ("Cannot normalize a zero length vector"): the PNG is still
    written, without that molecule's highlight, and the SDF carries per-molecule properties."""
    from rdkit import Chem

    z = np.load(FIX / "undrawable_highlight.npz")
    rep = evaluate(z["positions"], z["atom_types"], z["node_mask"], dataset="qm9")
    assert write_png(tmp_path / "m.png", rep, z["positions"], z["atom_types"], z["node_mask"]) == 1
    assert (tmp_path / "m.png").stat().st_size > 0
    write_sdf(tmp_path / "m.sdf", rep, z["positions"], z["atom_types"], z["node_mask"],
              properties={"stomax_target_alpha": np.array([81.25])})
    (mol,) = Chem.SDMolSupplier(str(tmp_path / "m.sdf"), sanitize=False, removeHs=False)
    assert mol.GetProp("stomax_target_alpha") == "81.25"


def test_png_of_undrawable_molecules_gives_empty_cells_with_reasons(tmp_path):
    """Atoms on top of each other (what a diverged sampler gives) make RDKit's drawer raise
    'Cannot normalize a zero length vector' when it highlights them; those molecules are drawn
    without the highlight (an empty cell with the reason where even that fails), the rest as usual,
    and the PNG is always written."""
    import warnings

    rng = np.random.default_rng(0)
    P = rng.normal(size=(6, 9, 3)) * 1.5
    P[:2] = 0.0  # every atom at the origin
    T, M = rng.integers(0, 5, size=(6, 9)), np.ones((6, 9), bool)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rep = evaluate(P, T, M)
    path = tmp_path / "grid.png"
    assert write_png(path, rep, P, T, M) == 6
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["grid.png"]  # no temporary left behind


def test_failed_sdf_write_leaves_no_temporary(tmp_path, arrays):
    P, T, M = arrays
    rep = evaluate(P, T, M)
    with pytest.raises(Exception):
        write_sdf(tmp_path / "m.sdf", rep, P[:3], T[:3], M[:3])  # fewer molecules than the report
    assert list(tmp_path.iterdir()) == []
