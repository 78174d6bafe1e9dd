"""The revisited protocol from 3D coordinates: bonds from RDKit's rdDetermineBonds (xyz2mol), the
length bands only as a named, counted fallback, and the edge cases a comparison with the reference
(isayevlab/geom-drugs-3dgen-evaluation) found.  Comparisons with the reference run when
STOMAX_REVISITED_REPO points at a checkout of it (skipped with the reason otherwise)."""
from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from stomax.evaluate import evaluate
from stomax.evaluate import _rdkit
from stomax.evaluate.revisited import atom_tuples, score_mol
from stomax.evaluate.tables import QM9_DECODER

from test_revisited import _arrays, _ref_verdict, _reference


def _embedded(smiles, seed=0):
    from rdkit import Chem
    from rdkit.Chem import AllChem

    m = Chem.AddHs(Chem.MolFromSmiles(smiles))
    if m.GetNumAtoms() > 1:
        assert AllChem.EmbedMolecule(m, randomSeed=seed) == 0, smiles
    else:
        m.AddConformer(Chem.Conformer(1), assignId=True)
    return m


def _sdf(path, mols):
    from rdkit import Chem

    w = Chem.SDWriter(str(path))
    for m in mols:
        w.write(m)
    w.close()
    return path


# ---------------------------------------------------------------------------- bonds from 3D

def test_bonds_charges_and_aromaticity_come_from_rdkit():
    """Molecules the length bands called unstable (an atom with one bond in the aromatic band; a
    charge on one of two symmetric oxygens) are stable from their coordinates: RDKit assigns the
    bonds, orders and charges (total charge from the input), and every bond source says so."""
    smiles = ["C/N=C1/CCCO1", "CC(=O)[O-]", "c1ccccc1O", "c1ccncc1", "[NH3+]CC(=O)[O-]", "CC(=O)N", "O=C1C=CC(=O)C=C1"]
    mols = [_embedded(s) for s in smiles]
    P, T, M, FC = _arrays(mols)
    rep = evaluate(P, T, M, dataset="geom", protocol="revisited", formal_charges=FC, n_jobs=1)
    assert [r.bond_source for r in rep.molecules] == ["rdkit"] * len(smiles)
    assert [r.stable for r in rep.molecules] == [True] * len(smiles), [r.reason for r in rep.molecules]
    assert all(r.valid for r in rep.molecules)
    assert rep.metrics["n_bonds_rdkit"] == len(smiles) and rep.metrics["n_bonds_fallback"] == 0
    # acetate: RDKit put the charge (total -1) on one oxygen, whichever the input named
    q = rep.formal_charges[1, :mols[1].GetNumAtoms()]
    assert sorted(q.tolist())[0] == -1 and q.sum() == -1
    # benzene's ring bonds are aromatic in the scored graph (the form of the reference's molecules)
    ring = rep.bonds[(rep.bonds[:, 0] == 2) & (rep.bonds[:, 4] == 1)]
    assert len(ring) == 6


def test_strained_cage_takes_the_covalent_radius_retry_and_is_counted():
    """Bicyclo[1.1.1]pentane: RDKit's default connectivity bonds the two bridgeheads (1.9 A apart)
    and no bond orders fit; the retry with covalent radii finds the true graph.  Counted per run."""
    m = _embedded("C1C2CC1C2")
    P, T, M, _ = _arrays([m])
    rep = evaluate(P, T, M, dataset="geom", protocol="revisited", n_jobs=1)
    r = rep.molecules[0]
    assert r.bond_source == "rdkit-radii" and r.stable and r.valid, r
    assert rep.metrics["n_bonds_rdkit_radii"] == 1 and rep.metrics["n_bonds_rdkit"] == 1
    assert "1 on the covalent-radius retry" in rep.table()


def test_no_input_ends_the_process():
    """Inputs on which RDKit's extended-Hueckel code ends the process (no valence electrons, too
    many, atoms at one point) are scored: [H+], H with charge +2, C with charge +4, two atoms at
    one point, a charged atom with its total charge (the path uses no Hueckel code)."""
    import subprocess
    import sys

    code = """
import numpy as np
from stomax.evaluate import evaluate
P = np.array([[[0., 0, 0], [0, 0, 0]]] * 4); P[3, 1] = [0, 0, 1e-9]
T = np.array([[0, 0], [0, 0], [2, 2], [2, 0]]); M = np.array([[1, 0], [1, 0], [1, 0], [1, 1]], bool)
FC = np.array([[1, 0], [2, 0], [4, 0], [0, 0]])
r = evaluate(P, T, M, dataset="geom", protocol="revisited", formal_charges=FC, n_jobs=1)
print("scored", len(r.molecules))
"""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and "scored 4" in res.stdout, (res.returncode, res.stdout, res.stderr[-500:])


def test_length_bands_are_a_named_counted_fallback(monkeypatch):
    """Where RDKit finds no assignment (here: two carbons at one point; and a molecule above the
    size guard) the length bands score it, the record names the fallback and RDKit's reason, and
    the run counts it (metrics key and a line of the table)."""
    good = _embedded("CCO")
    P, T, M, _ = _arrays([good, good])
    P[1, 1] = P[1, 0]  # atoms 0 and 1 at one point: no bond orders fit
    rep = evaluate(P, T, M, dataset="geom", protocol="revisited", n_jobs=1)
    assert rep.molecules[0].bond_source == "rdkit"
    src = rep.molecules[1].bond_source
    assert src.startswith("length-bands (rdDetermineBonds: ") and src.endswith(")")
    assert rep.metrics["n_bonds_fallback"] == 1
    assert "1 by the length-band fallback" in rep.table()
    assert not rep.molecules[1].stable and rep.molecules[1].reason
    # the per-molecule size guard of RDKit's bond-order search
    monkeypatch.setattr(_rdkit, "REVISITED_MAX_ATOMS", 5)
    rep = evaluate(P[:1], T[:1], M[:1], dataset="geom", protocol="revisited", n_jobs=1)
    assert "more than the 5 given to RDKit's bond-order search" in rep.molecules[0].bond_source
    assert rep.metrics["n_bonds_fallback"] == 1


def test_bond_order_search_is_bounded(monkeypatch):
    """DetermineBondOrders gets maxIterations: a bound too small for the molecule ends its search
    with RDKit's own exception, and the molecule takes the counted fallback (nothing hangs)."""
    monkeypatch.setattr(_rdkit, "REVISITED_MAX_ITERATIONS", 1)
    m = _embedded("c1ccc2ccccc2c1")
    P, T, M, _ = _arrays([m])
    rep = evaluate(P, T, M, dataset="geom", protocol="revisited", n_jobs=1)
    assert rep.molecules[0].bond_source.startswith("length-bands"), rep.molecules[0].bond_source
    assert "iteration" in rep.molecules[0].bond_source.lower()


def test_parallel_workers_give_the_serial_verdicts():
    """The coordinates travel to the RDKit worker processes: same records either way."""
    smiles = ["CCO", "c1ccccc1", "CC(=O)[O-]", "C1C2CC1C2", "O=C=O"] * 320
    mols = [_embedded(s) for s in sorted(set(smiles))]
    P, T, M, FC = _arrays([mols[sorted(set(smiles)).index(s)] for s in smiles])
    a = evaluate(P, T, M, dataset="geom", protocol="revisited", formal_charges=FC, n_jobs=1)
    b = evaluate(P, T, M, dataset="geom", protocol="revisited", formal_charges=FC, n_jobs=2)
    assert [r.to_dict() for r in a.molecules] == [r.to_dict() for r in b.molecules]
    assert (a.bonds == b.bonds).all() and (a.formal_charges == b.formal_charges).all()


def test_qm9_molecules_agree_with_their_true_bonds():
    """A slice of real QM9 (test split) scored from coordinates and from its true bonds (the
    qm9pack SMILES): the same verdict on every molecule of the slice (benchmarks/revisited_agreement.py
    runs the whole split)."""
    import sys
    from pathlib import Path

    from rdkit import Chem

    from stomax.data.qm9 import data_folder

    try:
        data_folder()
    except FileNotFoundError as e:
        pytest.skip(f"QM9 is not available: {e}")

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    try:
        from revisited_agreement import qm9_smiles
    finally:
        sys.path.pop(0)
    from stomax.data.qm9 import load_split

    d = load_split("test")
    sel = np.arange(0, len(d["index"]), 60)
    rep = evaluate(d["positions"][sel], d["atom_types"][sel], d["node_mask"][sel], dataset="qm9",
                   protocol="revisited", n_jobs=1)
    smi = qm9_smiles(d["index"][sel])
    truth = [score_mol(Chem.AddHs(Chem.MolFromSmiles(smi[int(i)]))) for i in d["index"][sel]]
    differ = [(int(i), r.reason) for i, r, t in zip(d["index"][sel], rep.molecules, truth)
              if (r.stable, r.valid) != (t.stable, t.valid)]
    assert len(sel) > 200 and differ == []
    assert rep.metrics["n_bonds_rdkit"] == len(sel)


# ---------------------------------------------------------------------------- edge cases

def test_quadruple_bond_counts_as_order_4():
    """C$C: each carbon has one quadruple bond (valence 4, no aromatic bond): stable, as the
    reference says; an aromatic bond is order 1.5 or flagged, never 4."""
    from rdkit import Chem

    assert atom_tuples(2, [(0, 1, 4)]) == [(0, 4), (0, 4)]
    assert atom_tuples(2, [(0, 1, 1.5)]) == [(1, 0), (1, 0)]
    assert atom_tuples(2, [(0, 1, 1, True)]) == [(1, 0), (1, 0)]
    r = score_mol(Chem.MolFromSmiles("C$C"))
    assert (r.stable, r.n_stable_atoms, r.n_atoms) == (True, 2, 2)


def test_quadruple_bond_and_dummy_atom_as_the_reference_scores_them():
    from rdkit import Chem

    ref = _reference()
    for smi in ("C$C", "[*]C", "[*]", "C[*]C", "[*]c1ccccc1", "[2H]C"):
        m = Chem.AddHs(Chem.MolFromSmiles(smi))
        r = score_mol(m)
        assert (r.valid, r.stable, r.n_stable_atoms, r.n_atoms) == _ref_verdict(ref, m), smi
    m = Chem.AddHs(Chem.MolFromSmiles("[*]C"))
    assert score_mol(m).n_atoms == m.GetNumAtoms() - 1  # the dummy atom is skipped, not counted


def test_lone_proton_and_empty_molecule_as_the_reference_scores_them(tmp_path):
    """[H+] from 3D (one atom, total charge +1): RDKit keeps the proton, valid, unstable (H+ is not
    in the table) — the reference's verdict on the same molecule; and a molecule whose only atom
    was removed (no atoms) at the graph level: valid and stable with 0 of 0 atoms, as the reference
    scores it (from 3D, zero atoms is invalid, "no atoms", as every input with no atoms is)."""
    from rdkit import Chem

    from stomax.evaluate.cli import eval_command

    hp = _embedded("[H+]")
    P, T, M, FC = _arrays([hp])
    rep = evaluate(P, T, M, dataset="geom", protocol="revisited", formal_charges=FC, n_jobs=1)
    r = rep.molecules[0]
    assert (r.valid, r.stable, r.n_stable_atoms, r.n_atoms) == (True, False, 0, 1)
    assert r.bond_source == "rdkit" and "H+1" in r.reason
    empty = Chem.RWMol(Chem.MolFromSmiles("[H+]"))
    empty.RemoveAtom(0)
    e = score_mol(empty.GetMol())
    assert (e.valid, e.stable, e.n_stable_atoms, e.n_atoms) == (True, True, 0, 0)
    res = CliRunner().invoke(eval_command, [str(_sdf(tmp_path / "h.sdf", [hp])), "--dataset", "geom",
                                            "--protocol", "revisited", "--sdf", str(tmp_path / "o.sdf")])
    assert res.exit_code == 0, res.output
    back = list(Chem.SDMolSupplier(str(tmp_path / "o.sdf"), sanitize=False, removeHs=False))
    assert back[0].GetAtomWithIdx(0).GetFormalCharge() == 1
    ref = _reference()
    assert _ref_verdict(ref, back[0]) == (True, False, 0, 1)
    assert _ref_verdict(ref, empty.GetMol()) == (True, True, 0, 0)


def test_element_outside_the_decoder_is_refused_per_molecule_not_scored_by_edms_rule():
    """Under the revisited protocol an element the decoder lacks cannot be bonded or looked up:
    the molecule is invalid with one line saying so, and none of its atoms counts as stable
    (EDM's rule, which still scores it under --protocol edm, is not used)."""
    m = _embedded("CO")
    P, T, M, _ = _arrays([m], QM9_DECODER)
    T[0, 0] = 7  # not a QM9 decoder index
    edm = evaluate(P, T, M, dataset="qm9", protocol="edm", n_jobs=1).molecules[0]
    rev = evaluate(P, T, M, dataset="qm9", protocol="revisited", n_jobs=1)
    r = rev.molecules[0]
    assert edm.n_stable_atoms > 0 and "revisited" not in edm.reason  # EDM's protocol: as before
    assert (r.valid, r.stable, r.n_stable_atoms) == (False, False, 0)
    assert r.reason.startswith("unknown element: type index 7 at atom 0") and "revisited protocol" in r.reason
    assert "\n" not in r.reason and not rev.atom_stable[0].any()


@pytest.mark.parametrize("smiles", ["[Na+].[Cl-]", "[Cu+2]"])
def test_eval_sdf_writes_a_charged_atom_outside_the_decoder_with_its_reason(tmp_path, smiles):
    """`stomax eval --protocol revisited --sdf` on a charged element the GEOM decoder lacks: no
    RDKit traceback; the SDF holds the molecule (a dummy atom for the unknown element, the
    decoder's atoms with their charges) and its reason."""
    from rdkit import Chem

    from stomax.evaluate.cli import eval_command

    mol = Chem.AddHs(Chem.MolFromSmiles(smiles))
    conf = Chem.Conformer(mol.GetNumAtoms())
    for k in range(mol.GetNumAtoms()):
        conf.SetAtomPosition(k, (3.0 * k, 0.0, 0.0))
    mol.AddConformer(conf, assignId=True)
    src = _sdf(tmp_path / "in.sdf", [mol])
    out = tmp_path / "out.sdf"
    res = CliRunner().invoke(eval_command, [str(src), "--dataset", "geom", "--protocol", "revisited",
                                            "--sdf", str(out)])
    assert res.exit_code == 0, res.output
    assert "Traceback" not in res.output and "wrote 1 molecules" in res.output
    back = list(Chem.SDMolSupplier(str(out), sanitize=False, removeHs=False))
    assert len(back) == 1 and back[0] is not None
    b = back[0]
    assert b.GetNumAtoms() == mol.GetNumAtoms() and b.GetAtomWithIdx(0).GetAtomicNum() == 0
    assert b.GetProp("stomax_reason").startswith("unknown element") and b.GetIntProp("stomax_valid") == 0
    if smiles.startswith("[Na+]"):
        assert b.GetAtomWithIdx(1).GetSymbol() == "Cl" and b.GetAtomWithIdx(1).GetFormalCharge() == -1


def test_sdf_export_with_coincident_atoms_reads_back_as_the_reference_reads_it(tmp_path):
    """Molecules with two (or all) atoms at one point: the SDF stomax writes reads back in RDKit
    the way the reference reads an SDF (sanitize=False, removeHs=False), every record, with the
    verdict stomax gave."""
    from rdkit import Chem

    from stomax.evaluate.export import write_sdf

    m = _embedded("CC(=O)O")
    P, T, M, FC = _arrays([m] * 4)
    P[1, 1] = P[1, 0]  # two carbons at one point
    P[2, 5] = P[2, 6]  # two hydrogens at one point
    P[3] = 0.0         # every atom at one point
    rep = evaluate(P, T, M, dataset="geom", protocol="revisited", formal_charges=FC, n_jobs=1)
    path = tmp_path / "c.sdf"
    assert write_sdf(path, rep, P, T, M, FC) == 4
    back = list(Chem.SDMolSupplier(str(path), sanitize=False, removeHs=False))
    assert len(back) == 4 and all(b is not None and b.GetNumAtoms() == m.GetNumAtoms() for b in back)
    ref = _reference()
    for b, r in zip(back, rep.molecules):
        assert _ref_verdict(ref, b) == (r.valid, r.stable, r.n_stable_atoms, r.n_atoms)


def test_exported_rdkit_graph_is_what_the_reference_reads(tmp_path):
    """The SDF written under the revisited protocol holds RDKit's bonds and charges: the
    reference's verdict on each record is stomax's."""
    from rdkit import Chem

    from stomax.evaluate.export import write_sdf

    mols = [_embedded(s) for s in ("CC(=O)[O-]", "c1ccncc1", "C/N=C1/CCCO1", "C1C2CC1C2", "[NH3+]CC(=O)[O-]")]
    P, T, M, FC = _arrays(mols)
    rep = evaluate(P, T, M, dataset="geom", protocol="revisited", formal_charges=FC, n_jobs=1)
    write_sdf(tmp_path / "r.sdf", rep, P, T, M, FC)
    back = list(Chem.SDMolSupplier(str(tmp_path / "r.sdf"), sanitize=False, removeHs=False))
    ref = _reference()
    assert [_ref_verdict(ref, b) for b in back] == [(r.valid, r.stable, r.n_stable_atoms, r.n_atoms)
                                                    for r in rep.molecules]
    assert all(r.stable for r in rep.molecules)


def test_edm_records_keep_their_fields():
    """EDM records (and their JSON lines) carry no bond source: the EDM output is as before."""
    m = _embedded("CCO")
    P, T, M, _ = _arrays([m], QM9_DECODER)
    rep = evaluate(P, T, M, dataset="qm9", protocol="edm", n_jobs=1)
    assert set(rep.molecules[0].to_dict()) == {"stable", "n_stable_atoms", "n_atoms", "valid", "smiles",
                                               "reason", "full_smiles", "n_fragments"}
    assert "n_bonds_fallback" not in rep.metrics and rep.formal_charges is None
