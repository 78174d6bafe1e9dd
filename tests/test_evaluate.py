"""The shared evaluator (stomax.evaluate): API, EDM agreement on fixtures,
robustness, files, CLI, shards, the opt-in revisited protocol."""
from __future__ import annotations

import json
import math
import pathlib
import pickle

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings, strategies as st

from stomax.evaluate import (Report, evaluate, evaluate_edm, evaluate_file, merge_reports,
                             read_molecules, write_npz)
from stomax.evaluate.io import MoleculeFileError, write_sdf, write_xyz

FIX = pathlib.Path(__file__).parent / "fixtures"
KEYS = ("atom_stability", "mol_stability", "validity", "uniqueness", "valid_and_unique",
        "n_molecules", "n_atoms", "dataset", "protocol", "stomax_version")


@pytest.fixture(scope="module")
def sample():
    with np.load(FIX / "qm9_sample.npz") as f:
        return {k: f[k] for k in f.files}


def _mol(symbols, coords):
    """One molecule as (positions (1,N,3), types (1,N)) in the QM9 decoder."""
    dec = ["H", "C", "N", "O", "F"]
    t = np.array([[dec.index(s) if s in dec else 99 for s in symbols]])
    return np.asarray(coords, dtype=np.float64)[None], t


METHANE = (["C", "H", "H", "H", "H"],
           [[0, 0, 0], [0.629, 0.629, 0.629], [-0.629, -0.629, 0.629], [-0.629, 0.629, -0.629],
            [0.629, -0.629, -0.629]])
WATER = (["O", "H", "H"], [[0, 0, 0], [0.757, 0.586, 0], [-0.757, 0.586, 0]])


# --------------------------------------------------------------------------- EDM agreement (CI)

def test_agrees_with_edm_reference_fixture(sample):
    """Per-molecule results of EDM's own code (recorded by benchmarks/make_fixtures.py)."""
    ref = json.loads((FIX / "qm9_edm_reference.json").read_text())["molecules"]
    rep = evaluate(sample["positions"], sample["atom_types"], sample["node_mask"])
    assert len(ref) == len(rep.molecules) == 300
    mism = [(k, r, m) for k, (r, m) in enumerate(zip(ref, rep.molecules))
            if (r["stable"], r["n_stable_atoms"], r["n_atoms"], r["valid"]) !=
            (m.stable, m.n_stable_atoms, m.n_atoms, m.valid) or (r["valid"] and r["smiles"] != m.smiles)]
    assert mism == []
    # the perturbed thirds exercise both outcomes
    assert 0 < sum(r["stable"] for r in ref[100:200]) < 100
    assert 0 < sum(r["valid"] for r in ref[200:]) < 100


def test_metrics_keys_and_ranges(sample):
    m = evaluate(sample["positions"], sample["atom_types"], sample["node_mask"]).metrics
    for k in KEYS:
        assert k in m
    for k in KEYS[:5]:
        assert 0.0 <= m[k] <= 1.0
    assert m["valid_and_unique"] == pytest.approx(m["validity"] * m["uniqueness"])
    assert m["dataset"] == "qm9" and m["protocol"] == "edm" and "novelty" not in m
    json.dumps(m)


def test_input_forms_agree(sample):
    P, T, M = sample["positions"][:60], sample["atom_types"][:60].astype(np.int64), sample["node_mask"][:60]
    base = evaluate(P, T, M).molecules
    one_hot = np.eye(5, dtype=np.float32)[T]
    for args in [(torch.from_numpy(P), torch.from_numpy(T), torch.from_numpy(M)),
                 (P, one_hot, M[..., None]),
                 (torch.from_numpy(P), torch.from_numpy(one_hot), torch.from_numpy(M[..., None]).float())]:
        assert evaluate(*args).molecules == base
    # padding entries may hold anything
    P2, T2 = P.copy(), T.copy()
    P2[~M] = np.nan
    T2[~M] = 77
    assert evaluate(P2, T2, M).molecules == base
    # masked atoms need not come first
    perm = np.argsort(np.random.default_rng(0).random(M.shape), axis=1)
    assert [m.stable for m in evaluate(np.take_along_axis(P, perm[..., None], 1),
                                       np.take_along_axis(T, perm, 1),
                                       np.take_along_axis(M, perm, 1)).molecules] == [m.stable for m in base]


def test_edm_sampler_tensors(sample):
    """EDM's sample() returns one_hot, charges, x, node_mask (M,N,1)."""
    T = torch.from_numpy(sample["atom_types"][:30].astype(np.int64))
    mask = torch.from_numpy(sample["node_mask"][:30])[..., None].float()
    one_hot = torch.nn.functional.one_hot(T, 5).float() * mask
    charges = torch.from_numpy(sample["charges"][:30].astype(np.int64))[..., None] * mask
    x = torch.from_numpy(sample["positions"][:30])
    a = evaluate_edm(one_hot=one_hot, charges=charges, x=x, node_mask=mask)
    b = evaluate_edm({"one_hot": [one_hot[:10], one_hot[10:]], "x": [x[:10], x[10:]],
                      "node_mask": [mask[:10], mask[10:]]})
    c = evaluate(sample["positions"][:30], sample["atom_types"][:30], sample["node_mask"][:30])
    assert a.molecules == b.molecules == c.molecules


def test_single_molecule_and_known_answers():
    P, T = _mol(*METHANE)
    rep = evaluate(P[0], T[0])
    m = rep.molecules[0]
    assert m.stable and m.valid and m.smiles == "[H]C([H])([H])[H]" and m.n_stable_atoms == 5
    P, T = _mol(*WATER)
    assert evaluate(P, T).molecules[0].stable


def test_novelty_and_reference_files(sample, tmp_path):
    P, T, M = sample["positions"][:100], sample["atom_types"][:100], sample["node_mask"][:100]
    rep = evaluate(P, T, M)
    smi = [m.full_smiles for m in rep.molecules[:50] if m.full_smiles]
    r1 = evaluate(P, T, M, reference_smiles=smi)
    assert 0.0 < r1.metrics["novelty"] < 1.0
    (tmp_path / "r.pickle").write_bytes(pickle.dumps(smi))
    (tmp_path / "r.json").write_text(json.dumps(smi))
    (tmp_path / "r.txt").write_text("\n".join(smi))
    for name in ("r.pickle", "r.json", "r.txt"):
        assert evaluate(P, T, M, reference_smiles=tmp_path / name).metrics["novelty"] == r1.metrics["novelty"]
    with pytest.raises(FileNotFoundError):
        evaluate(P, T, M, reference_smiles=str(tmp_path / "missing.txt"))


def test_merge_reports_uniqueness_on_merged_set(sample):
    P, T, M = sample["positions"][:80], sample["atom_types"][:80], sample["node_mask"][:80]
    # two shards with the same molecules: per shard everything is unique, merged half is
    a = evaluate(P, T, M)
    b = evaluate(P, T, M)
    merged = merge_reports([a, b])
    both = evaluate(np.concatenate([P, P]), np.concatenate([T, T]), np.concatenate([M, M]))
    assert merged.metrics["uniqueness"] == pytest.approx(both.metrics["uniqueness"])
    assert merged.metrics["uniqueness"] == pytest.approx(a.metrics["uniqueness"] / 2)
    assert merged.metrics["n_molecules"] == 160
    with pytest.raises(ValueError):
        merge_reports([a, evaluate(P, T, M, protocol="revisited")])
    # shards saved as JSON in other processes merge the same way
    again = merge_reports([Report.from_json(a.to_json(molecules=True)), Report.from_json(b.to_json(molecules=True))])
    assert again.metrics == merged.metrics


def test_bad_arguments_raise_clear_errors(sample):
    P, T, M = sample["positions"][:5], sample["atom_types"][:5], sample["node_mask"][:5]
    with pytest.raises(ValueError, match="unknown dataset"):
        evaluate(P, T, M, dataset="zinc")
    with pytest.raises(ValueError, match="unknown protocol"):
        evaluate(P, T, M, protocol="fast")
    with pytest.raises(ValueError, match="shape"):
        evaluate(P[:, :, :2], T, M)
    with pytest.raises(ValueError, match="classes"):
        evaluate(P, np.eye(7)[T], M)
    with pytest.raises(ValueError, match="node_mask"):
        evaluate(P, T, M[:, :3])


# --------------------------------------------------------------------------- robustness

def _pad_batch(mols):
    N = max(max(len(t) for t, _ in mols), 1)
    P = np.zeros((len(mols), N, 3))
    T = np.zeros((len(mols), N), dtype=np.int64)
    M = np.zeros((len(mols), N), dtype=bool)
    for k, (t, p) in enumerate(mols):
        n = len(t)
        P[k, :n], T[k, :n], M[k, :n] = p, t, True
    return P, T, M


def test_pathological_molecules_scored_with_reasons():
    rng = np.random.default_rng(0)
    meth_t, meth_p = [1, 0, 0, 0, 0], np.array(METHANE[1], dtype=float)
    big_p = rng.uniform(0, 25, size=(500, 3))
    mols = [
        (meth_t, meth_p),                                         # 0 fine
        (meth_t, np.where(np.arange(5)[:, None] == 2, np.nan, meth_p)),  # 1 NaN
        (meth_t, np.where(np.arange(5)[:, None] == 1, np.inf, meth_p)),  # 2 inf
        ([], np.zeros((0, 3))),                                   # 3 zero atoms
        ([1], np.zeros((1, 3))),                                  # 4 one atom
        ([1, 0, 0, 0, 42], meth_p),                               # 5 unknown element
        ([1, 1, 0, 0, 0], np.zeros((5, 3))),                      # 6 coincident atoms
        (list(rng.integers(0, 5, 500)), big_p),                   # 7 500 atoms
        (meth_t, meth_p + 10.0),                                  # 8 fine again
        ([1, 0, 0, 0, -1], meth_p),                               # 9 negative type index
    ]
    rep = evaluate(*_pad_batch(mols))
    r = rep.molecules
    assert len(r) == 10
    assert r[0].stable and r[0].valid and r[8].stable and r[8].valid and r[0].smiles == r[8].smiles
    for k in (1, 2):
        assert not r[k].valid and not r[k].stable and "non-finite" in r[k].reason
    assert not r[3].valid and not r[3].stable and r[3].reason == "no atoms" and r[3].n_atoms == 0
    assert not r[4].stable and r[4].n_atoms == 1  # EDM: a lone C is unstable; RDKit reads it as methane
    for k in (5, 9):
        assert not r[k].valid and "unknown element" in r[k].reason
    assert not r[6].valid and not r[6].stable and "sanitization" in r[6].reason
    assert r[7].n_atoms == 500
    m = rep.metrics
    assert m["n_molecules"] == 10 and m["n_atoms"] == sum(len(t) for t, _ in mols)
    for k in ("atom_stability", "mol_stability", "validity", "uniqueness"):
        assert 0 <= m[k] <= 1 and math.isfinite(m[k])


def test_empty_batch():
    rep = evaluate(np.zeros((0, 4, 3)), np.zeros((0, 4), dtype=int), np.zeros((0, 4), dtype=bool))
    assert rep.metrics["n_molecules"] == 0 and rep.metrics["validity"] == 0.0


@st.composite
def molecule_batches(draw):
    M = draw(st.integers(1, 6))
    N = draw(st.integers(0, 9))
    coord = st.one_of(st.floats(-4, 4, width=32), st.sampled_from([0.0, np.nan, np.inf, -np.inf, 1e30]))
    P = np.array(draw(st.lists(coord, min_size=M * N * 3, max_size=M * N * 3)), dtype=np.float32).reshape(M, N, 3)
    T = np.array(draw(st.lists(st.integers(-2, 6), min_size=M * N, max_size=M * N)), dtype=np.int64).reshape(M, N)
    mask = np.array(draw(st.lists(st.booleans(), min_size=M * N, max_size=M * N)), dtype=bool).reshape(M, N)
    return P, T, mask


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(molecule_batches())
def test_property_never_crashes_and_is_batch_independent(batch):
    P, T, mask = batch
    rep = evaluate(P, T, mask, n_jobs=1)
    assert len(rep.molecules) == len(P)
    for k in ("atom_stability", "mol_stability", "validity", "uniqueness", "valid_and_unique"):
        assert 0.0 <= rep.metrics[k] <= 1.0
    assert rep.metrics["n_atoms"] == int(mask.sum())
    for rec, n in zip(rep.molecules, mask.sum(1)):
        assert rec.n_atoms == n and 0 <= rec.n_stable_atoms <= n
        assert rec.valid == (rec.smiles is not None) or rec.reason
        if rec.stable:
            assert rec.n_stable_atoms == n > 0
    # a molecule's outcome does not depend on the rest of the batch
    k = len(P) // 2
    alone = evaluate(P[k:k + 1], T[k:k + 1], mask[k:k + 1], n_jobs=1).molecules[0]
    assert alone == rep.molecules[k]


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.0, 0.3))
def test_property_rigid_motion_invariance(seed, noise):
    """Scores depend on distances only: rotating/translating changes nothing
    (up to float round-off on exact threshold ties, excluded by float64)."""
    with np.load(FIX / "qm9_sample.npz") as f:
        k = seed % 300
        P = f["positions"][k:k + 1].astype(np.float64)
        T, mask = f["atom_types"][k:k + 1], f["node_mask"][k:k + 1]
    rng = np.random.default_rng(seed)
    P = P + rng.normal(scale=noise, size=P.shape)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    P2 = P @ q.T + rng.normal(size=3) * 5
    a, b = evaluate(P, T, mask, n_jobs=1).molecules[0], evaluate(P2, T, mask, n_jobs=1).molecules[0]
    d1 = np.linalg.norm(P[0, :, None] - P[0, None], axis=-1) * 100
    d2 = np.linalg.norm(P2[0, :, None] - P2[0, None], axis=-1) * 100
    thr = np.array([74, 109, 101, 96, 92, 154, 147, 143, 135, 145, 140, 136, 148, 142, 134, 129, 120, 125,
                    121, 116, 113, 110])
    near = np.abs((np.minimum(d1, d2)[..., None] - (thr[None, None] + np.array([[0], [3], [5], [10]])).ravel())).min() < 1e-6
    if not near:
        assert (a.stable, a.n_stable_atoms, a.valid, a.smiles) == (b.stable, b.n_stable_atoms, b.valid, b.smiles)


# --------------------------------------------------------------------------- files

def test_npz_roundtrip(tmp_path, sample):
    P, T, M = sample["positions"][:40], sample["atom_types"][:40], sample["node_mask"][:40]
    write_npz(tmp_path / "s.npz", P, T, M, charges=sample["charges"][:40])
    d = read_molecules(tmp_path / "s.npz")
    assert np.array_equal(d["positions"], P) and np.array_equal(d["node_mask"], M)
    assert evaluate_file(tmp_path / "s.npz").molecules == evaluate(P, T, M).molecules
    write_npz(tmp_path / "oh.npz", P, np.eye(5)[T], M[..., None])
    assert evaluate_file(tmp_path / "oh.npz").molecules == evaluate(P, T, M).molecules
    with pytest.raises(ValueError, match="node_mask"):
        write_npz(tmp_path / "bad.npz", P, T, M[:, :4])


def test_xyz_and_sdf_fixtures_agree_with_arrays(sample):
    a = evaluate_file(FIX / "qm9_sample.xyz")
    b = evaluate_file(FIX / "qm9_sample.sdf")
    c = evaluate(sample["positions"][:20].astype(np.float64), sample["atom_types"][:20], sample["node_mask"][:20])
    assert a.metrics["n_molecules"] == b.metrics["n_molecules"] == 20
    assert [m.smiles for m in a.molecules] == [m.smiles for m in b.molecules] == [m.smiles for m in c.molecules]
    assert [m.stable for m in a.molecules] == [m.stable for m in c.molecules]


def test_xyz_sdf_writers_roundtrip(tmp_path, sample):
    P, T, M = sample["positions"][:5], sample["atom_types"][:5], sample["node_mask"][:5]
    write_xyz(tmp_path / "a.xyz", P, T, M)
    write_sdf(tmp_path / "a.sdf", P, T, M)
    for f in ("a.xyz", "a.sdf"):
        d = read_molecules(tmp_path / f)
        assert np.array_equal(d["node_mask"].sum(1), M.sum(1))
        np.testing.assert_allclose(d["positions"][d["node_mask"]], P[M], atol=1e-4)


def test_malformed_files(tmp_path):
    good = "5\nmethane\n" + "".join(f"{s} {x} {y} {z}\n" for s, (x, y, z) in zip(*METHANE))
    # XYZ is positional: a truncated last block or a malformed atom line refuses the file, naming the line
    (tmp_path / "t.xyz").write_text(good + good + "5\ncut\nC 0 0 0\nH 0 0 1\n")
    with pytest.raises(MoleculeFileError, match=r"line 15: molecule 3 announces 5 atoms .*truncated"):
        evaluate_file(tmp_path / "t.xyz")
    (tmp_path / "m.xyz").write_text(good + "3\nbad\nO 0 0 zero\nH 1 0 0\nH 0 1 0\n" + good)
    with pytest.raises(MoleculeFileError, match=r"line 10: expected atom 1 of 3"):
        evaluate_file(tmp_path / "m.xyz")
    # unknown element symbol
    (tmp_path / "u.xyz").write_text("2\nx\nXx 0 0 0\nH 0 0 1\n")
    assert "unknown element" in evaluate_file(tmp_path / "u.xyz").molecules[0].reason
    # not an xyz at all
    (tmp_path / "g.xyz").write_text("hello world\n")
    with pytest.raises(MoleculeFileError, match="atom count"):
        evaluate_file(tmp_path / "g.xyz")
    # truncated / garbage npz
    (tmp_path / "x.npz").write_bytes(b"PK\x03\x04garbage")
    with pytest.raises(MoleculeFileError, match="npz"):
        read_molecules(tmp_path / "x.npz")
    np.savez(tmp_path / "k.npz", coords=np.zeros((1, 2, 3)))
    with pytest.raises(MoleculeFileError, match="positions"):
        read_molecules(tmp_path / "k.npz")
    # truncated SDF: refused, naming the incomplete last record
    sdf = (FIX / "qm9_sample.sdf").read_text()
    (tmp_path / "t.sdf").write_text(sdf[: int(len(sdf) * 0.5)])
    with pytest.raises(MoleculeFileError, match=r"record \d+ \(line \d+\).*truncated"):
        evaluate_file(tmp_path / "t.sdf")
    with pytest.raises(MoleculeFileError, match="unknown molecule file type"):
        read_molecules(FIX / "qm9_edm_reference.json")
    with pytest.raises(FileNotFoundError):
        read_molecules(tmp_path / "nope.xyz")
    (tmp_path / "e.xyz").write_text("")
    with pytest.raises(MoleculeFileError, match="holds no molecules"):
        evaluate_file(tmp_path / "e.xyz")


# --------------------------------------------------------------------------- CLI

def test_cli_table_json_merge_and_errors(tmp_path):
    from click.testing import CliRunner
    from stomax.evaluate.cli import eval_command

    runner = CliRunner()
    r = runner.invoke(eval_command, [str(FIX / "qm9_sample.npz")])
    assert r.exit_code == 0, r.output
    assert "molecule stability" in r.output and "validity" in r.output
    r = runner.invoke(eval_command, [str(FIX / "qm9_sample.npz"), "--json"])
    m = json.loads(r.output)
    assert all(k in m for k in KEYS) and m["n_molecules"] == 300
    # a copy of the file (not the same file twice, which is refused) is merged, with a warning
    import shutil

    shutil.copy(FIX / "qm9_sample.npz", tmp_path / "copy.npz")
    r2 = runner.invoke(eval_command, [str(FIX / "qm9_sample.npz"), str(tmp_path / "copy.npz"), "--json"])
    m2 = json.loads(r2.stdout)
    assert m2["n_molecules"] == 600 and m2["uniqueness"] == pytest.approx(m["uniqueness"] / 2)
    assert "identical contents" in r2.stderr
    ref = tmp_path / "ref.txt"
    ref.write_text("[H]C([H])([H])[H]\n")
    r3 = runner.invoke(eval_command, [str(FIX / "qm9_sample.xyz"), "--reference", str(ref), "--json",
                                      "--molecules", str(tmp_path / "mols.jsonl")])
    assert r3.exit_code == 0 and json.loads(r3.output)["novelty"] == 1.0
    assert len((tmp_path / "mols.jsonl").read_text().splitlines()) == 20
    (tmp_path / "bad.npz").write_bytes(b"nope")
    r4 = runner.invoke(eval_command, [str(tmp_path / "bad.npz")])
    assert r4.exit_code != 0 and "npz" in r4.output
    r5 = runner.invoke(eval_command, [str(FIX / "qm9_sample.npz"), "--protocol", "revisited", "--json"])
    assert json.loads(r5.output)["protocol"] == "revisited"


# --------------------------------------------------------------------------- GEOM and revisited

def test_geom_setting():
    from stomax.evaluate.tables import GEOM_DECODER

    # thiophene-like S with two C neighbours + CH3-Cl
    syms = ["C", "Cl", "H", "H", "H"]
    P = np.array([[0, 0, 0], [1.78, 0, 0], [-0.36, 1.03, 0], [-0.36, -0.51, 0.89], [-0.36, -0.51, -0.89]])
    T = np.array([[GEOM_DECODER.index(s) for s in syms]])
    rep = evaluate(P[None], T, dataset="geom")
    assert rep.molecules[0].stable and rep.molecules[0].smiles == "[H]C([H])([H])Cl"
    oh = np.eye(16)[T]
    assert evaluate(P[None], oh, dataset="geom").molecules == rep.molecules
    with pytest.raises(ValueError, match="classes"):
        evaluate(P[None], np.eye(5)[T % 5], dataset="geom")


def test_revisited_is_opt_in_and_differs_where_it_should():
    P, T = _mol(*METHANE)
    assert evaluate(P, T).metrics["protocol"] == "edm"
    # two separate molecules: EDM keeps the largest fragment, revisited needs one fragment
    P2, T2 = _mol(*WATER)
    PP = np.concatenate([P[0], P2[0] + 8.0])[None]
    TT = np.concatenate([T[0], T2[0]])[None]
    e, r = evaluate(PP, TT).molecules[0], evaluate(PP, TT, protocol="revisited").molecules[0]
    assert e.valid and e.smiles == "[H]C([H])([H])[H]" and e.n_fragments == 2
    assert not r.valid and "fragments" in r.reason
    # ammonium: N with 4 bonds is stable only when its +1 formal charge is known
    nh4 = np.array([[0, 0, 0], [0.59, 0.59, 0.59], [-0.59, -0.59, 0.59], [-0.59, 0.59, -0.59], [0.59, -0.59, -0.59]])
    T4 = np.array([[2, 0, 0, 0, 0]])
    fc = np.array([[1, 0, 0, 0, 0]])
    assert not evaluate(nh4[None], T4).molecules[0].stable
    assert not evaluate(nh4[None], T4, protocol="revisited").molecules[0].stable
    rv = evaluate(nh4[None], T4, protocol="revisited", formal_charges=fc).molecules[0]
    assert rv.stable and rv.valid and rv.smiles == "[H][N+]([H])([H])[H]"


def test_revisited_aromatic_ring_counts_as_kekule():
    """Benzene with all C-C at 1.395 A: EDM's tables call every ring bond
    single (139.5 pm >= 134 + 5), so EDM marks all six C unstable; the
    revisited protocol counts the ring bonds as aromatic."""
    ang = np.arange(6) * np.pi / 3
    c = np.stack([1.395 * np.cos(ang), 1.395 * np.sin(ang), np.zeros(6)], 1)
    h = np.stack([2.48 * np.cos(ang), 2.48 * np.sin(ang), np.zeros(6)], 1)
    P = np.concatenate([c, h])[None]
    T = np.array([[1] * 6 + [0] * 6])
    e = evaluate(P, T).molecules[0]
    r = evaluate(P, T, protocol="revisited").molecules[0]
    assert not e.stable and e.n_stable_atoms == 6
    assert r.stable and r.n_stable_atoms == 12
