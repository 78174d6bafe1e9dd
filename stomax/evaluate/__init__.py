"""stomax's shared evaluator: EDM's molecule metrics, molecule by molecule.

>>> from stomax.evaluate import evaluate
>>> report = evaluate(positions, atom_types, node_mask, dataset="qm9")
>>> report.metrics["mol_stability"], report.molecules[0].smiles

Protocol "edm" (the default; what every paper in the table uses), as in EDM's
``qm9/analyze.py`` and ``qm9/rdkit_functions.py``:

* bonds from inter-atomic distances with EDM's bond-length tables and margins
  (10 / 5 / 3 pm for single / double / triple); an atom is stable iff its
  bond-order sum is an allowed valence (H 1, C 4, N 3, O 2, F 1, ...); atom
  stability is pooled over all atoms, a molecule is stable iff all its atoms are;
* validity: RDKit sanitises the molecule built from the same bonds (implicit
  hydrogens allowed); the molecule's SMILES is that of its largest fragment;
* uniqueness = distinct valid SMILES / valid; V*U = validity x uniqueness;
  novelty = unique SMILES absent from the reference / unique;
* GEOM-Drugs: EDM's 16-element decoder, only tabulated pairs bond, full
  orders for stability and single bonds for RDKit.

Distances are computed exactly as EDM does (numpy arithmetic for stability,
``torch.cdist`` for the RDKit graph) so results agree bit for bit.

Protocol "revisited" (opt-in, Nikitin et al. 2025, "GEOM-Drugs Revisited",
arXiv:2505.00169; :mod:`stomax.evaluate.revisited`): the same distance bonds, full bond orders
for RDKit also on GEOM, ring bonds with aromatic lengths become aromatic bonds, and an atom is
stable iff its (aromatic bonds, other valence) is in the reference's table for its element and
formal charge (charges from SDF files or ``formal_charges=``); a molecule is valid only if it
sanitises as a single fragment.  ``revisited.score_mol(mol)`` applies the same rule to an RDKit
molecule with its own bonds, as the reference's code does.  It is never the default.
"""
from .core import (MoleculeRecord, Report, evaluate, evaluate_edm, merge_reports, compute_metrics,
                   load_reference, PROTOCOLS, DATASETS)
from .io import evaluate_file, read_molecules, write_npz

__all__ = ["evaluate", "evaluate_file", "evaluate_edm", "merge_reports", "Report", "MoleculeRecord",
           "read_molecules", "write_npz", "compute_metrics", "load_reference", "PROTOCOLS", "DATASETS"]
