"""stomax's shared evaluator: EDM's molecule metrics, molecule by molecule.

>>> from stomax.evaluate import evaluate
>>> report = evaluate(positions, atom_types, node_mask, dataset="qm9")
>>> report.metrics["mol_stability"]
"""
from .core import (MoleculeRecord, Report, evaluate, evaluate_edm, merge_reports, compute_metrics,
                   load_reference, PROTOCOLS, DATASETS)
from .io import evaluate_file, read_molecules, write_npz

__all__ = ["evaluate", "evaluate_file", "evaluate_edm", "merge_reports", "Report", "MoleculeRecord",
           "read_molecules", "write_npz", "compute_metrics", "load_reference", "PROTOCOLS", "DATASETS"]
