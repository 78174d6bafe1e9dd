"""QM9 from qm9pack with EDM's split: proof that it is EDM's split.

Expected values are the statistics EDM hard-codes in
``configs/datasets_config.py`` (qm9_with_h, qm9_without_h, qm9_second_half),
which EDM computed on its training split.  A split drawn with any other seed
or row order fails them.
"""
from __future__ import annotations

import time

import numpy as np
import pytest

from stomax.data import qm9

# --- EDM's numbers (configs/datasets_config.py) ------------------------------
EDM_N_NODES = {22: 3393, 17: 13025, 23: 4848, 21: 9970, 19: 13832, 20: 9482, 16: 10644, 13: 3060,
               15: 7796, 25: 1506, 18: 13364, 12: 1689, 11: 807, 24: 539, 14: 5136, 26: 48, 7: 16,
               10: 362, 8: 49, 9: 124, 27: 266, 4: 4, 29: 25, 6: 9, 5: 5, 3: 1}
EDM_ATOM_TYPES = {0: 923537, 1: 635559, 2: 101476, 3: 140202, 4: 2323}  # H C N O F
EDM_N_HEAVY = {9: 83366, 8: 13625, 7: 2404, 6: 475, 5: 91, 4: 25, 3: 7, 1: 2, 2: 5}
EDM_SECOND_HALF_N_NODES = {19: 6944, 12: 845, 20: 4794, 21: 4962, 27: 132, 25: 754, 18: 6695, 14: 2587,
                           15: 3865, 22: 1701, 17: 6461, 16: 5344, 23: 2380, 13: 1541, 24: 267, 10: 178,
                           7: 7, 11: 412, 8: 25, 9: 62, 29: 15, 26: 17, 4: 3, 3: 1, 6: 5, 5: 3}
EDM_SECOND_HALF_ATOM_TYPES = {1: 317604, 2: 50852, 3: 70033, 0: 461622, 4: 1164}


@pytest.fixture(scope="module")
def train():
    return qm9.load_split("train")


def _hist(a):
    u, c = np.unique(a, return_counts=True)
    return {int(k): int(v) for k, v in zip(u, c)}


def test_split_sizes_disjoint_and_complete():
    idx = {s: qm9.load_split(s)["index"] for s in qm9.SPLITS}
    assert {s: len(v) for s, v in idx.items()} == {"train": 100_000, "valid": 17_748, "test": 13_083}
    allidx = np.concatenate(list(idx.values()))
    assert len(np.unique(allidx)) == 130_831
    for v in idx.values():  # EDM's rows come out in ascending GDB order
        assert np.all(np.diff(v) > 0)
    # the 3,054 GDB indices missing from qm9pack are exactly the excluded ones
    assert 133_885 - len(allidx) == 3_054 and allidx.max() <= 133_885 and allidx.min() >= 1


def test_arrays_shapes_dtypes(train):
    M = 100_000
    assert train["positions"].shape == (M, 29, 3) and train["positions"].dtype == np.float32
    assert train["atom_types"].shape == (M, 29) and np.issubdtype(train["atom_types"].dtype, np.integer)
    assert train["charges"].shape == (M, 29) and train["node_mask"].dtype == bool
    assert np.array_equal(train["node_mask"].sum(1), train["num_atoms"])
    assert np.array_equal(train["charges"] > 0, train["node_mask"])
    z = np.array([1, 6, 7, 8, 9])
    m = train["node_mask"]
    assert np.array_equal(z[train["atom_types"][m]], train["charges"][m])
    assert not np.any(train["positions"][~m])  # padding is zero
    # masked atoms come first (EDM's layout)
    assert np.all(np.diff(m.astype(int), axis=1) <= 0)


def test_train_node_histogram_is_edms(train):
    assert _hist(train["num_atoms"]) == EDM_N_NODES


def test_train_atom_type_totals_are_edms(train):
    assert _hist(train["atom_types"][train["node_mask"]]) == EDM_ATOM_TYPES


def test_train_heavy_atom_histogram_is_edms(train):
    assert _hist((train["charges"] > 1).sum(1)) == EDM_N_HEAVY


def test_second_half_statistics_are_edms(train):
    """EDM's qm9_second_half: seed(42) permutation over train rows, [50000:];
    matches only if our rows are in EDM's order."""
    np.random.seed(42)
    perm = np.random.permutation(100_000)[50_000:]
    assert _hist(train["num_atoms"][perm]) == EDM_SECOND_HALF_N_NODES
    t = train["atom_types"][perm][train["node_mask"][perm]]
    assert _hist(t) == EDM_SECOND_HALF_ATOM_TYPES


def test_other_seed_fails_the_check():
    d = qm9.load_all()
    perm = np.random.RandomState(1).permutation(qm9.N_MOLECULES)[:100_000]
    assert _hist(d["num_atoms"][perm]) != EDM_N_NODES


def test_cache_makes_second_call_fast():
    qm9.load_split("valid")
    t = time.perf_counter()
    d = qm9.load_split("valid")
    assert time.perf_counter() - t < 5.0
    assert len(d["index"]) == 17_748


def test_unknown_split():
    with pytest.raises(ValueError, match="unknown QM9 split"):
        qm9.load_split("training")
    assert len(qm9.load_split("val")["index"]) == 17_748


def test_edm_layout_arrays_match_edm_format():
    a = qm9.edm_arrays("test")
    for k in ("num_atoms", "charges", "positions", "index", "mu", "alpha", "homo", "lumo", "gap",
              "Cv", "U0", "omega1", "U0_thermo", "Cv_thermo"):
        assert k in a, k
    assert a["positions"].dtype == np.float32 and a["charges"].dtype == np.int64
    assert a["mu"].dtype == np.float32 and a["U0_thermo"].dtype == np.float64
    assert a["charges"].shape[1] == a["num_atoms"].max()
    # GeoBFN's loader asserts these two
    assert np.all((a["charges"] != 0).sum(1) == a["num_atoms"])
    assert np.all(np.any((a["positions"] != 0).sum(1) == a["num_atoms"][:, None], axis=1))
    np.testing.assert_allclose(a["Cv_thermo"], 2.981 * a["num_atoms"])


def test_data_cli_writes_and_reuses(tmp_path):
    from click.testing import CliRunner
    from stomax.data.cli import data_group

    r = CliRunner().invoke(data_group, ["qm9", "--out", str(tmp_path), "--edm-layout", "--split", "test",
                                        "--no-smiles"])
    assert r.exit_code == 0, r.output
    # the EDM layout alone (the 112 MB of stomax arrays only when asked), each file with its size
    assert (tmp_path / "qm9" / "test.npz").exists() and not (tmp_path / "qm9_test.npz").exists()
    mb = (tmp_path / "qm9" / "test.npz").stat().st_size / 1e6
    assert f"written  {mb:7.1f} MB  {tmp_path / 'qm9' / 'test.npz'}" in r.output
    assert f"{mb:.1f} MB written" in r.output
    r2 = CliRunner().invoke(data_group, ["qm9", "--out", str(tmp_path), "--edm-layout", "--arrays", "--split",
                                         "test", "--no-smiles"])
    assert r2.exit_code == 0 and "kept" in r2.output and (tmp_path / "qm9_test.npz").exists()
    from stomax.evaluate.io import read_molecules

    d = read_molecules(tmp_path / "qm9_test.npz")
    assert d["positions"].shape == (13_083, 29, 3)
