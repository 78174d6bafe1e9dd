"""The "revisited" protocol against its reference (Nikitin et al. 2025, "GEOM-Drugs Revisited",
isayevlab/geom-drugs-3dgen-evaluation): the same verdict molecule by molecule.

The reference's ``compute_molecules_stability`` takes RDKit molecules with their bonds (explicit
hydrogens, aromatic bonds as RDKit AROMATIC bonds).  ``stomax.evaluate.revisited.score_mol``
takes the same input; the 3D path (``evaluate(..., protocol="revisited")``) applies the same rule
to the bonds it perceives from coordinates, and its SDF export writes those bonds so that the
reference can read them.  Comparisons with the reference code run when STOMAX_REVISITED_REPO
points at a checkout of it (skipped with the reason otherwise)."""
from __future__ import annotations

import sys
import warnings

import numpy as np
import pytest

from stomax.evaluate import evaluate
from stomax.evaluate.revisited import VALENCE_TUPLES, score_mol

from conftest import upstream_repo

#: aromatic rings (neutral, fused, hetero), charges, radicals, hypervalent atoms, elements and
#: charge states the table lacks, salts (two fragments)
HAND_SET = [
    "c1ccccc1", "c1ccncc1", "c1cc[nH]c1", "c1ccoc1", "c1ccsc1", "c1ccc2ccccc2c1", "c1ccc2[nH]ccc2c1",
    "c1cnc[nH]1", "c1ncc2nc[nH]c2n1", "Cn1cnc2c1c(=O)n(C)c(=O)n2C", "O=c1cc[nH]cc1", "c1cc[nH+]cc1",
    "[O-][n+]1ccccc1", "C[n+]1ccccc1", "c1ccc(cc1)[N+](=O)[O-]", "Oc1ccccc1", "Nc1ccccc1", "c1ccc2c(c1)sc1ccccc12",
    "Clc1ccc(Br)cc1I", "Fc1ccccc1F", "c1ccc(-c2ccccc2)cc1", "O=C1C=CC(=O)C=C1", "c1cc2ccc3cccc4ccc(c1)c2c34",
    "[cH-]1cccc1", "c1cc[cH+]ccc1", "C[S+](C)C", "C[O+](C)C", "[NH4+]", "C[N+](C)(C)C", "CC(=O)[O-]",
    "[NH3+]CC(=O)[O-]", "CS(=O)(=O)[O-]", "OP(=O)([O-])[O-]", "[N-]=[N+]=[N-]", "C[N+]#N", "[C-]#[O+]",
    "C[N+]#[C-]", "[O-]c1ccccc1", "C[NH-]", "[B-](F)(F)(F)F", "CB(C)C", "C[Si](C)(C)C", "FS(F)(F)(F)(F)F",
    "CS(C)=O", "CS(=O)(=O)C", "ClP(Cl)(Cl)(Cl)Cl", "CP(C)C", "CP(=O)(C)C", "C[P+](C)(C)C", "CI(Cl)Cl",
    "c1ccc(cc1)I(=O)", "[CH3]", "[CH2]C", "C[CH]C", "[O]O", "[NH2]", "CC(C)(C)[N]([O])C(C)(C)C", "[CH]",
    "[C]", "c1cc[c]cc1", "[O][O]", "[Cl-]", "[Br-]", "[Na+].[Cl-]", "[K+].CC(=O)[O-]", "C.C", "[H][H]",
    "[H+]", "[OH-]", "[OH3+]", "C[Se]C", "[AlH3]", "C[As](C)C", "[Hg]", "Cl[Hg]Cl", "[Bi](C)(C)C",
    "O=[N+]([O-])c1ccc(cc1)[N+](=O)[O-]", "c1ccc2c(c1)ccc1ccccc12", "n1ccccc1-c1ccccn1", "C1=CC=CC=C1",
    "C1=CC=CC=CC=C1", "c1ccc2c(c1)[nH]c1ccccc12", "Cc1ccc(S(=O)(=O)N)cc1", "O=S1(=O)C=CC=C1",
    "c1ccc2c(c1)oc1ccccc12", "[nH]1cccc1", "c1c[n-]cc1", "C[n+]1cc[nH]c1", "c1ccc[se]1", "C=[N+]=[N-]",
    "[S-]C#N", "S=C=S", "O=C=O", "C#N", "C=O", "NC(=O)N", "OC(=O)c1ccccc1O", "CC(=O)Oc1ccccc1C(=O)O",
]


def _variants(mol):
    """The molecule as RDKit perceives it (aromatic bonds), its Kekule form, and a broken copy
    (one hydrogen removed: a radical site), all with explicit hydrogens."""
    from rdkit import Chem

    out = [mol]
    k = Chem.Mol(mol)
    try:
        Chem.Kekulize(k, clearAromaticFlags=True)
        out.append(k)
    except ValueError:
        pass
    hs = [a.GetIdx() for a in mol.GetAtoms() if a.GetAtomicNum() == 1]
    if hs:
        rw = Chem.RWMol(mol)
        rw.RemoveAtom(hs[-1])
        for a in rw.GetAtoms():
            a.SetNoImplicit(True)
        out.append(rw.GetMol())
    return out


def _molecules(n_qm9: int = 2000):
    from rdkit import Chem, RDLogger

    RDLogger.DisableLog("rdApp.*")
    smiles = list(HAND_SET)
    try:
        from stomax.data.qm9 import train_smiles

        qm9 = train_smiles()
        smiles += qm9[:: max(1, len(qm9) // n_qm9)] + [s for s in qm9 if "+" in s or "-]" in s]
    except Exception:  # noqa: BLE001 - QM9 not available here: the hand set alone
        pass
    mols = []
    for s in smiles:
        m = Chem.MolFromSmiles(s)
        assert m is not None, s
        mols.extend(_variants(Chem.AddHs(m)))
    return smiles, mols


def _reference():
    repo = upstream_repo("revisited")
    sys.path.insert(0, str(repo))
    try:
        from geom_utils.molecule_stability import compute_molecules_stability
    finally:
        sys.path.remove(str(repo))
    return compute_molecules_stability


def _arrays(mols, decoder=None):
    """Padded (positions, type indices, mask, formal charges); -1 for an element the decoder lacks."""
    from stomax.evaluate.tables import GEOM_DECODER

    decoder = GEOM_DECODER if decoder is None else decoder
    N = max(m.GetNumAtoms() for m in mols)
    P = np.zeros((len(mols), N, 3))
    T = np.zeros((len(mols), N), dtype=np.int64)
    FC = np.zeros_like(T)
    M = np.zeros((len(mols), N), dtype=bool)
    for k, m in enumerate(mols):
        n = m.GetNumAtoms()
        P[k, :n] = m.GetConformer().GetPositions()
        T[k, :n] = [decoder.index(a.GetSymbol()) if a.GetSymbol() in decoder else -1 for a in m.GetAtoms()]
        FC[k, :n] = [a.GetFormalCharge() for a in m.GetAtoms()]
        M[k, :n] = True
    return P, T, M, FC


def _ref_verdict(fn, mol):
    from rdkit import Chem

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # it warns for every charge state its table lacks
        valid, stable, n_stable, n_atoms = fn([Chem.Mol(mol)])
    return bool(valid[0]), bool(stable[0]), int(n_stable[0]), int(n_atoms[0])


def test_table_examples_without_the_reference():
    """A few verdicts that follow from the table alone."""
    from rdkit import Chem

    def verdict(smi, hs=True):
        m = Chem.MolFromSmiles(smi)
        r = score_mol(Chem.AddHs(m) if hs else m)
        return r.valid, r.stable

    assert verdict("c1ccccc1") == (True, True)            # C: (2 aromatic, 1)
    assert verdict("c1ccncc1") == (True, True)            # N: (2, 0)
    assert verdict("c1cc[nH+]cc1") == (True, True)        # N+: (2, 1)
    assert verdict("C[N+](=O)[O-]") == (True, True)       # N+: (0, 4), O-: (0, 1)
    assert verdict("[CH3]") == (True, False)              # a radical: C (0, 3) is not allowed
    assert verdict("[Na+].[Cl-]") == (False, False)       # two fragments; Na is not in the table
    assert verdict("c1ccccc1", hs=False) == (True, False)  # hydrogens must be atoms of the graph
    assert set(VALENCE_TUPLES) == {"Br", "C", "N", "H", "S", "O", "F", "Cl", "P", "I", "Si", "B", "Bi"}
    bad = score_mol(Chem.AddHs(Chem.MolFromSmiles("[CH3]")))
    assert "unstable atom 0" in bad.reason and "(0,4)" in bad.reason


def test_graph_level_agrees_with_the_reference_molecule_by_molecule():
    ref = _reference()
    smiles, mols = _molecules()
    disagree = []
    for k, m in enumerate(mols):
        ours = score_mol(m)
        theirs = _ref_verdict(ref, m)
        if (ours.valid, ours.stable, ours.n_stable_atoms, ours.n_atoms) != theirs:
            disagree.append((k, ours, theirs))
    n_stable = sum(_ref_verdict(ref, m)[1] for m in mols[:400])
    print(f"\nrevisited vs reference (graph level): {len(mols)} molecules from {len(smiles)} SMILES, "
          f"{len(disagree)} disagreements")
    assert disagree == []
    assert len(mols) > 3 * len(HAND_SET) and 0 < n_stable < 400  # both verdicts are exercised


def test_3d_path_agrees_with_the_reference_on_its_own_bonds(tmp_path):
    """Embedded 3D molecules scored by stomax's revisited protocol; the SDF it exports (its
    bonds, aromatic where it counted them aromatic, formal charges) read by the reference the way
    its compute_molecule_stability.py reads an SDF: the same validity, stability and stable-atom
    count."""
    from rdkit import Chem
    from rdkit.Chem import AllChem
    from stomax.evaluate.export import write_sdf
    from stomax.evaluate.tables import GEOM_DECODER

    ref = _reference()
    mols3d = []
    for s in HAND_SET + ["CCO", "CC(=O)N", "c1ccc(O)cc1C(=O)O", "CCN(CC)CC", "C1CCOC1"]:
        m = Chem.AddHs(Chem.MolFromSmiles(s))
        if m.GetNumAtoms() < 2 or any(a.GetSymbol() not in GEOM_DECODER for a in m.GetAtoms()):
            continue
        if AllChem.EmbedMolecule(m, randomSeed=0) != 0:
            continue
        mols3d.append(m)
    P, T, M, FC = _arrays(mols3d)
    rep = evaluate(P, T, M, dataset="geom", protocol="revisited", formal_charges=FC)
    write_sdf(tmp_path / "rev.sdf", rep, P, T, M, FC)
    back = list(Chem.SDMolSupplier(str(tmp_path / "rev.sdf"), sanitize=False, removeHs=False))
    assert len(back) == len(mols3d)
    disagree = [k for k, (m, r) in enumerate(zip(back, rep.molecules))
                if _ref_verdict(ref, m) != (r.valid, r.stable, r.n_stable_atoms, r.n_atoms)]
    same_graph = sum(score_mol(m).stable == r.stable for m, r in zip(mols3d, rep.molecules))
    print(f"\nrevisited 3D path vs reference on the exported bonds: {len(back)} molecules, "
          f"{len(disagree)} disagreements (validity, stability, stable atoms); stability equal to the SMILES graph's for "
          f"{same_graph}/{len(back)} (the rest: bonds perceived from the embedded coordinates differ)")
    assert disagree == []
    assert 0 < sum(r.stable for r in rep.molecules) < len(back)
    assert 0 < sum(r.valid for r in rep.molecules) < len(back)
