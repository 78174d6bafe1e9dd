"""Hardening catalogue, class 4: `stomax eval` on bad input.  Every case is either refused with
one line naming the file and the problem (exit != 0, no traceback), or gives the documented
result (scored, with a warning where the numbers need one)."""
from __future__ import annotations

import json
import os
import pickle

import numpy as np
import pytest

from _hardening import FIX, assert_ok, break_deflate, assert_refused, run, stomax_subprocess
from stomax.evaluate import evaluate

METHANE = "5\nmethane\nC 0 0 0\nH 0.63 0.63 0.63\nH -0.63 -0.63 0.63\nH -0.63 0.63 -0.63\nH 0.63 -0.63 -0.63\n"


@pytest.fixture(scope="module")
def sample():
    with np.load(FIX / "qm9_sample.npz") as z:
        return {k: z[k] for k in ("positions", "atom_types", "node_mask")}


def _npz(tmp, name, **arrays):
    p = tmp / name
    np.savez(p, **arrays)
    return p


def _write(tmp, name, data):
    p = tmp / name
    (p.write_bytes if isinstance(data, bytes) else p.write_text)(data)
    return p


def _corrupt_deflate(tmp, s):
    """A compressed .npz (what the bench writes) whose first member's deflate stream is broken:
    reading it raises zlib.error."""
    p = tmp / "zlib.npz"
    np.savez_compressed(p, **s)
    return break_deflate(p)


def _crc(tmp, s):
    p = tmp / "crc.npz"
    np.savez(p, **s)
    b = bytearray(p.read_bytes())
    b[len(b) // 3] ^= 0xFF
    p.write_bytes(bytes(b))
    return p


def _truncated_npz(tmp, s):
    p = tmp / "half.npz"
    np.savez_compressed(p, **s)
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    return p


def _sdf(tmp, name, cut=None, insert=None):
    text = (FIX / "qm9_sample.sdf").read_text()
    if cut is not None:
        text = text[: int(len(text) * cut)]
    if insert is not None:
        recs = text.split("$$$$\n")
        text = "$$$$\n".join(recs[:2] + [insert] + recs[2:])
    return _write(tmp, name, text)


S = "sample"  # placeholder: the case needs the sample arrays
# (case id, builder(tmp, sample) -> path, words the one error line must contain)
REFUSED_FILES = [
    ("npz-no-node_mask", lambda t, s: _npz(t, "nm.npz", positions=s["positions"], atom_types=s["atom_types"]),
     ["nm.npz", "node_mask"]),
    ("npz-no-arrays", lambda t, s: _npz(t, "e.npz"), ["e.npz", "positions"]),
    ("npz-zero-molecules", lambda t, s: _npz(t, "m0.npz", positions=np.zeros((0, 4, 3)),
                                             atom_types=np.zeros((0, 4), int), node_mask=np.zeros((0, 4), bool)),
     ["m0.npz", "no molecules"]),
    ("npz-no-atom_types", lambda t, s: _npz(t, "nt.npz", positions=s["positions"], node_mask=s["node_mask"]),
     ["nt.npz", "atom_types"]),
    ("npz-bool-atom_types", lambda t, s: _npz(t, "b.npz", positions=s["positions"],
                                              atom_types=s["atom_types"].astype(bool), node_mask=s["node_mask"]),
     ["b.npz", "atom_types", "bool"]),
    ("npz-complex-positions", lambda t, s: _npz(t, "c.npz", positions=s["positions"] + 1j,
                                                atom_types=s["atom_types"], node_mask=s["node_mask"]),
     ["c.npz", "positions", "complex"]),
    ("npz-string-positions", lambda t, s: _npz(t, "str.npz", positions=s["positions"].astype(str),
                                               atom_types=s["atom_types"], node_mask=s["node_mask"]),
     ["str.npz", "positions"]),
    ("npz-positions-not-xyz", lambda t, s: _npz(t, "p2.npz", positions=s["positions"][..., :2],
                                                atom_types=s["atom_types"], node_mask=s["node_mask"]),
     ["p2.npz", "(M, N, 3)"]),
    ("npz-mask-shape", lambda t, s: _npz(t, "ms.npz", positions=s["positions"], atom_types=s["atom_types"],
                                         node_mask=s["node_mask"][:, :5]), ["ms.npz", "node_mask shape"]),
    ("npz-mask-not-0-1", lambda t, s: _npz(t, "mf.npz", positions=s["positions"], atom_types=s["atom_types"],
                                           node_mask=s["node_mask"] * 0.5), ["mf.npz", "node_mask"]),
    ("npz-fractional-types", lambda t, s: _npz(t, "ft.npz", positions=s["positions"],
                                               atom_types=s["atom_types"] + 0.5, node_mask=s["node_mask"]),
     ["ft.npz", "atom_types"]),
    ("npz-one_hot-wrong-K", lambda t, s: _npz(t, "k.npz", positions=s["positions"],
                                              one_hot=np.eye(7)[s["atom_types"]], node_mask=s["node_mask"]),
     ["k.npz", "one_hot has 7 classes"]),
    ("npz-object-array", lambda t, s: _npz(t, "obj.npz", positions=np.array([[1, 2], [3]], dtype=object),
                                           atom_types=s["atom_types"], node_mask=s["node_mask"]),
     ["obj.npz", "positions"]),
    ("npz-zlib-error", _corrupt_deflate, ["zlib.npz", "zlib.error", "positions"]),
    ("npz-bad-crc", _crc, ["crc.npz", "corrupt"]),
    ("npz-truncated", _truncated_npz, ["half.npz", "not a readable .npz"]),
    ("npz-random-bytes", lambda t, s: _write(t, "r.npz", os.urandom(4000)), ["r.npz", "not a readable .npz"]),
    ("npz-is-a-npy", lambda t, s: (np.save(t / "a.npy", s["positions"]), os.replace(t / "a.npy", t / "a.npz"),
                                   t / "a.npz")[-1], ["a.npz", ".npy"]),
    ("unknown-suffix", lambda t, s: _write(t, "mols.txt", METHANE), ["mols.txt", "unknown molecule file type"]),
    ("sdf-garbage-text", lambda t, s: _write(t, "g.sdf", "hello world\nthis is not sdf\n"),
     ["g.sdf", "record 1", "not an SDF file"]),
    ("sdf-random-bytes", lambda t, s: _write(t, "r.sdf", os.urandom(5000)), ["r.sdf", "not an SDF file"]),
    ("sdf-empty", lambda t, s: _write(t, "e.sdf", ""), ["e.sdf", "no molecules"]),
    ("sdf-whitespace-only", lambda t, s: _write(t, "w.sdf", "\n  \n\n"), ["w.sdf"]),
    ("sdf-truncated-last-record", lambda t, s: _sdf(t, "t.sdf", cut=0.5), ["t.sdf", "truncated"]),
    ("sdf-garbage-record-inside", lambda t, s: _sdf(t, "mid.sdf", insert="junk\nmore junk\n"),
     ["mid.sdf", "record 3"]),
    ("xyz-empty", lambda t, s: _write(t, "e.xyz", ""), ["e.xyz", "no molecules"]),
    ("xyz-not-xyz", lambda t, s: _write(t, "n.xyz", "hello world\n"), ["n.xyz", "line 1", "atom count"]),
    ("xyz-random-bytes", lambda t, s: _write(t, "r.xyz", os.urandom(3000)), ["r.xyz", "not an XYZ file"]),
    ("xyz-count-too-large", lambda t, s: _write(t, "big.xyz", METHANE.replace("5\n", "7\n", 1) + METHANE),
     ["big.xyz", "line 8", "fewer atom lines than its count 7"]),
    ("xyz-count-too-small", lambda t, s: _write(t, "small.xyz", METHANE.replace("5\n", "3\n", 1) + METHANE),
     ["small.xyz", "line 6", "more atom lines than its count 3"]),
    ("xyz-truncated-last-block", lambda t, s: _write(t, "cut.xyz", METHANE + "5\ncut\nC 0 0 0\n"),
     ["cut.xyz", "line 8", "truncated"]),
    ("xyz-bad-coordinate", lambda t, s: _write(t, "bc.xyz", METHANE.replace("H 0.63 0.63 0.63", "H 0.63 zero 0.63")),
     ["bc.xyz", "line 4", "atom 2 of 5"]),
    ("xyz-count-with-words", lambda t, s: _write(t, "w.xyz", "5 atoms\n" + METHANE.split("\n", 1)[1]),
     ["w.xyz", "line 1"]),
    ("xyz-negative-count", lambda t, s: _write(t, "neg.xyz", "-2\nx\n"), ["neg.xyz", "line 1"]),
    ("missing-file", lambda t, s: t / "nope.npz", ["nope.npz"]),
]


@pytest.mark.parametrize("case,build,needles", REFUSED_FILES, ids=[c[0] for c in REFUSED_FILES])
def test_bad_file_is_refused_with_one_line(tmp_path, sample, case, build, needles):
    res = run("eval", build(tmp_path, sample))
    assert_refused(res, *needles)
    assert "stability" not in res.output, "numbers printed for a refused file"


@pytest.mark.parametrize("case,build,needles", [c for c in REFUSED_FILES if c[0] in
                                                ("sdf-garbage-text", "xyz-count-too-large", "npz-no-node_mask")],
                         ids=["sdf", "xyz", "npz"])
def test_a_bad_file_among_good_ones_refuses_the_merge(tmp_path, sample, case, build, needles):
    res = run("eval", FIX / "qm9_sample.npz", build(tmp_path, sample), FIX / "qm9_sample.xyz")
    assert_refused(res, *needles)


def test_fifo_named_npz_does_not_block(tmp_path):
    fifo = tmp_path / "pipe.npz"
    os.mkfifo(fifo)
    r = stomax_subprocess("eval", fifo, timeout=60)
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert "pipe.npz" in r.stderr and "FIFO" in r.stderr


def test_a_folder_named_npz_is_refused(tmp_path):
    (tmp_path / "d.npz").mkdir()
    res = run("eval", tmp_path / "d.npz")
    assert res.exit_code != 0 and "Traceback" not in res.output and "d.npz" in res.output


@pytest.mark.parametrize("spelling", ["same", "dot-slash", "symlink", "hardlink"])
def test_the_same_file_twice_is_refused(tmp_path, spelling, monkeypatch):
    src = tmp_path / "a.xyz"
    src.write_text(METHANE)
    monkeypatch.chdir(tmp_path)
    other = {"same": "a.xyz", "dot-slash": "./a.xyz", "symlink": "link.xyz", "hardlink": "hard.xyz"}[spelling]
    if spelling == "symlink":
        os.symlink(src, tmp_path / other)
    if spelling == "hardlink":
        os.link(src, tmp_path / other)
    assert_refused(run("eval", "a.xyz", other), other, "given twice")


def test_an_identical_copy_is_scored_with_a_warning(tmp_path):
    (tmp_path / "b.npz").write_bytes((FIX / "qm9_sample.npz").read_bytes())
    one = json.loads(assert_ok(run("eval", FIX / "qm9_sample.npz", "--json")).stdout)
    res = assert_ok(run("eval", FIX / "qm9_sample.npz", tmp_path / "b.npz", "--json"))
    two = json.loads(res.stdout)
    assert two["n_molecules"] == 2 * one["n_molecules"]
    assert two["uniqueness"] == pytest.approx(one["uniqueness"] / 2)
    assert "identical contents" in res.stderr and "b.npz" in res.stderr


def test_far_coordinates_keep_the_edm_score_and_warn(tmp_path, sample):
    p = _npz(tmp_path, "far.npz", positions=sample["positions"] * 1e30, atom_types=sample["atom_types"],
             node_mask=sample["node_mask"])
    res = assert_ok(run("eval", p, "--json"))
    m = json.loads(res.stdout)
    assert m["validity"] == 1.0 and m["atom_stability"] < 0.5  # EDM's protocol, unchanged
    assert "far.npz" in res.stderr and "beyond 1000 A" in res.stderr and "EDM" in res.stderr
    rep = pytest.warns(UserWarning, evaluate, sample["positions"] * 1e30, sample["atom_types"], sample["node_mask"])
    assert rep.warnings and "300 of 300" in rep.warnings[0]


def test_ordinary_coordinates_give_no_warning(sample):
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rep = evaluate(sample["positions"], sample["atom_types"], sample["node_mask"], n_jobs=1)
    assert rep.warnings == []


def test_non_finite_coordinates_are_scored_invalid_with_a_reason(tmp_path, sample):
    P = sample["positions"].copy()
    P[0, 0, 0] = np.nan
    res = assert_ok(run("eval", _npz(tmp_path, "nan.npz", positions=P, atom_types=sample["atom_types"],
                                     node_mask=sample["node_mask"])))
    assert "non-finite coordinates" in res.output


def test_bool_one_hot_and_edm_mask_shape_are_accepted(tmp_path, sample):
    ref = json.loads(assert_ok(run("eval", FIX / "qm9_sample.npz", "--json")).stdout)
    p = _npz(tmp_path, "oh.npz", positions=sample["positions"], one_hot=np.eye(5, dtype=bool)[sample["atom_types"]],
             node_mask=sample["node_mask"][..., None])
    got = json.loads(assert_ok(run("eval", p, "--json")).stdout)
    assert {k: got[k] for k in ("validity", "atom_stability", "n_atoms")} == \
        {k: ref[k] for k in ("validity", "atom_stability", "n_atoms")}


@pytest.mark.parametrize("bad,match", [
    (lambda s: {**s, "atom_types": s["atom_types"].astype(bool)}, "atom_types"),
    (lambda s: {**s, "positions": s["positions"].astype(np.complex64)}, "complex"),
    (lambda s: {**s, "node_mask": s["node_mask"] * 2}, "node_mask"),
], ids=["bool-types", "complex-positions", "mask-values"])
def test_python_api_refuses_the_same_inputs(sample, bad, match):
    d = bad(sample)
    with pytest.raises(ValueError, match=match):
        evaluate(d["positions"], d["atom_types"], d["node_mask"])


# ------------------------------------------------------------------ --molecules and --reference

def test_molecules_into_a_missing_folder_fails_before_scoring(tmp_path):
    res = run("eval", FIX / "qm9_sample.npz", "--molecules", tmp_path / "no" / "m.jsonl")
    assert_refused(res, "--molecules", "does not exist")
    assert "stability" not in res.output


def test_molecules_file_is_written_whole(tmp_path):
    out = tmp_path / "m.jsonl"
    assert_ok(run("eval", FIX / "qm9_sample.npz", "--molecules", out))
    assert len(out.read_text().splitlines()) == 300
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def _evil_pickle(tmp_path):
    marker = tmp_path / "PWNED"
    payload = f"cos\nsystem\n(S'touch {marker}'\ntR.".encode()
    return _write(tmp_path, "evil.pickle", payload), marker


REFERENCE_CASES = [
    ("truncated-pickle", lambda t: _write(t, "r.pickle", pickle.dumps(["C", "CC"])[:-3]), ["r.pickle", "pickle"]),
    ("pickle-of-dict", lambda t: _write(t, "d.pickle", pickle.dumps({"C": 1})), ["d.pickle", "a dict"]),
    ("pickle-list-of-ints", lambda t: _write(t, "i.pickle", pickle.dumps([1, 2])), ["i.pickle", "int entry"]),
    ("garbage-pickle", lambda t: _write(t, "g.pkl", os.urandom(300)), ["g.pkl"]),
    ("json-not-a-list", lambda t: _write(t, "r.json", '{"a": 1}'), ["r.json", "a dict"]),
    ("json-invalid", lambda t: _write(t, "b.json", "[1, 2"), ["b.json", "JSON"]),
    ("empty-txt", lambda t: _write(t, "e.txt", "\n\n"), ["e.txt", "no SMILES"]),
    ("binary-txt", lambda t: _write(t, "b.txt", b"\xff\xfe\x00\x81" * 50), ["b.txt", "not a text file"]),
    ("missing", lambda t: t / "nope.txt", ["nope.txt", "no such file"]),
    ("folder", lambda t: (t / "dir.txt").mkdir() or t / "dir.txt", ["dir.txt"]),
]


@pytest.mark.parametrize("case,build,needles", REFERENCE_CASES, ids=[c[0] for c in REFERENCE_CASES])
def test_bad_reference_is_refused_before_scoring(tmp_path, case, build, needles):
    res = run("eval", FIX / "qm9_sample.npz", "--reference", build(tmp_path))
    assert_refused(res, "--reference", *needles)
    assert "stability" not in res.output


def test_reference_pickle_that_runs_code_is_refused_and_not_run(tmp_path):
    evil, marker = _evil_pickle(tmp_path)
    assert_refused(run("eval", FIX / "qm9_sample.npz", "--reference", evil), "evil.pickle", "os.system")
    assert not marker.exists(), "the pickle's payload ran"


@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
def test_edm_style_smiles_pickles_are_read(tmp_path, protocol):
    """EDM's qm9_smiles.pickle is a pickled list of str; sets are read too (any protocol)."""
    p = tmp_path / "qm9_smiles.pickle"
    p.write_bytes(pickle.dumps(["C", "[H]C([H])([H])[H]"], protocol=protocol))
    res = assert_ok(run("eval", FIX / "qm9_sample.xyz", "--reference", p, "--json"))
    assert 0.0 <= json.loads(res.stdout)["novelty"] <= 1.0
    s = tmp_path / "set.pickle"
    s.write_bytes(pickle.dumps({"C", "CC"}, protocol=protocol))
    assert_ok(run("eval", FIX / "qm9_sample.xyz", "--reference", s))


def test_every_file_is_checked_before_any_is_scored(tmp_path, sample, monkeypatch):
    """A bad second file is refused before the first is scored (no scoring time is lost)."""
    import stomax.evaluate.core as core

    calls = []
    real = core.evaluate
    monkeypatch.setattr(core, "evaluate", lambda *a, **k: calls.append(1) or real(*a, **k))
    import stomax.evaluate.io as io

    monkeypatch.setattr(io, "evaluate", core.evaluate)
    bad = _npz(tmp_path, "bad.npz", positions=sample["positions"], atom_types=sample["atom_types"] + 0.5,
               node_mask=sample["node_mask"])
    assert_refused(run("eval", FIX / "qm9_sample.npz", bad), "bad.npz", "atom_types")
    assert calls == []
