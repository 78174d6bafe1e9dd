"""The embedded model's data layout (EDM's QM9 with hydrogens): what the sampler, the trainer
and the loader share, in one place."""
from __future__ import annotations

import numpy as np

from ..evaluate.tables import QM9_DECODER

ATOM_DECODER = QM9_DECODER
ATOM_CHARGES = (1, 6, 7, 8, 9)
#: atoms-per-molecule histogram of EDM's QM9 train split (equals EDM's qm9_with_h n_nodes)
QM9_N_NODES = {3: 1, 4: 4, 5: 5, 6: 9, 7: 16, 8: 49, 9: 124, 10: 362, 11: 807, 12: 1689,
               13: 3060, 14: 5136, 15: 7796, 16: 10644, 17: 13025, 18: 13364, 19: 13832,
               20: 9482, 21: 9970, 22: 3393, 23: 4848, 24: 539, 25: 1506, 26: 48, 27: 266,
               29: 25}
MAX_N_NODES = 29
#: EDM's input normalisation: x / 1, one-hot / 4, charge / 10
NORM_X, NORM_ONEHOT, NORM_CHARGE = 1.0, 4.0, 10.0


def n_nodes_distribution() -> tuple[np.ndarray, np.ndarray]:
    """``(sizes, probabilities)`` of :data:`QM9_N_NODES`."""
    sizes = np.array(sorted(QM9_N_NODES), dtype=np.int64)
    counts = np.array([QM9_N_NODES[int(s)] for s in sizes], dtype=np.float64)
    return sizes, counts / counts.sum()
