"""Bond-length and valence data of the EDM evaluation protocol.

The numbers follow the tables published with EDM (Hoogeboom et al., 2022,
"Equivariant Diffusion for Molecule Generation in 3D"), which in turn were
taken from http://www.wiredchemist.com/chemistry/data/bond_energies_lengths.html
and http://chemistry-reference.com/tables/Bond%20Lengths%20and%20Enthalpies.pdf.
Lengths are in picometres; an unordered pair is listed once.

A pair bonds with order k when its distance (pm) is strictly below the order-k
length plus the order-k margin (10 / 5 / 3 pm), checked from single upwards;
a higher order requires the lower ones (see :mod:`stomax.evaluate.bonds`).
"""
from __future__ import annotations

import numpy as np

# --- data ------------------------------------------------------------------

_SINGLE = """
H-H 74   H-C 109  H-N 101  H-O 96   H-F 92   H-B 119  H-Si 148 H-P 144
H-As 152 H-S 134  H-Cl 127 H-Br 141 H-I 161
C-C 154  C-N 147  C-O 143  C-F 135  C-Si 185 C-P 184  C-S 182  C-Cl 177
C-Br 194 C-I 214
N-N 145  N-O 140  N-F 136  N-Cl 175 N-Br 214 N-S 168  N-I 222  N-P 177
O-O 148  O-F 142  O-Br 172 O-S 151  O-P 163  O-Si 163 O-Cl 164 O-I 194
F-F 142  F-S 158  F-Si 160 F-Cl 166 F-Br 178 F-P 156  F-I 187
B-Cl 175
Si-Si 233 Si-S 200 Si-Cl 202 Si-Br 215 Si-I 243
Cl-Cl 199 Cl-P 203 Cl-S 207 Cl-Br 214
S-S 204  S-Br 225 S-P 210  S-I 234
Br-Br 228 Br-P 222
P-P 221
I-I 266
"""

_DOUBLE = """
C-C 134 C-N 129 C-O 120 C-S 160
N-N 125 N-O 121
O-O 121 O-P 150
P-S 186
"""

_TRIPLE = """
C-C 120 C-N 116 C-O 113
N-N 110
"""

MARGINS_PM = (10.0, 5.0, 3.0)

# Allowed total bond order per element (EDM protocol).
ALLOWED_VALENCE: dict[str, tuple[int, ...]] = {
    "H": (1,), "C": (4,), "N": (3,), "O": (2,), "F": (1,), "B": (3,), "Al": (3,),
    "Si": (4,), "P": (3, 5), "S": (4,), "Cl": (1,), "As": (3,), "Br": (1,), "I": (1,),
    "Hg": (1, 2), "Bi": (3, 5),
}

QM9_DECODER = ("H", "C", "N", "O", "F")
GEOM_DECODER = ("H", "B", "C", "N", "O", "F", "Al", "Si", "P", "S", "Cl", "As", "Br", "I", "Hg", "Bi")
DECODERS = {"qm9": QM9_DECODER, "geom": GEOM_DECODER}

ATOMIC_NUMBER = {
    "H": 1, "He": 2, "Li": 3, "Be": 4, "B": 5, "C": 6, "N": 7, "O": 8, "F": 9, "Ne": 10,
    "Na": 11, "Mg": 12, "Al": 13, "Si": 14, "P": 15, "S": 16, "Cl": 17, "Ar": 18, "K": 19,
    "Ca": 20, "Se": 34, "As": 33, "Br": 35, "I": 53, "Hg": 80, "Bi": 83, "Sn": 50, "Ge": 32,
    "Zn": 30, "Cu": 29, "Fe": 26, "Na+": 11,
}


def _parse(block: str) -> dict[frozenset, float]:
    out: dict[frozenset, float] = {}
    toks = block.split()
    for pair, val in zip(toks[::2], toks[1::2]):
        a, b = pair.split("-")
        key = frozenset((a, b))
        if key in out:
            raise ValueError(f"duplicate pair {pair}")
        out[key] = float(val)
    return out


BOND_LENGTHS_PM = tuple(_parse(b) for b in (_SINGLE, _DOUBLE, _TRIPLE))


def bond_length(order: int, a: str, b: str) -> float | None:
    """Tabulated length (pm) of an order-``order`` a-b bond, or None."""
    return BOND_LENGTHS_PM[order - 1].get(frozenset((a, b)))


def threshold_tables(decoder) -> np.ndarray:
    """(3, K, K) float64 thresholds in pm (length + margin); -inf where a pair
    has no tabulated bond of that order (so it never bonds)."""
    K = len(decoder)
    T = np.full((3, K, K), -np.inf)
    for o in range(3):
        for i, a in enumerate(decoder):
            for j, b in enumerate(decoder):
                v = bond_length(o + 1, a, b)
                if v is not None:
                    T[o, i, j] = v + MARGINS_PM[o]
    return T


MAX_VALENCE_COL = 16  # valence sums >= this are never allowed


def valence_table(decoder) -> np.ndarray:
    """(K+1, MAX_VALENCE_COL+1) bool: allowed[t, v]; row K is 'unknown'."""
    K = len(decoder)
    A = np.zeros((K + 1, MAX_VALENCE_COL + 1), dtype=bool)
    for i, a in enumerate(decoder):
        for v in ALLOWED_VALENCE.get(a, ()):
            A[i, v] = True
    return A
