"""A fake adapter for the bench tests (and its own contract tests).

It implements the bench methods of :class:`stomax.adapter.Adapter` without any network: each
molecule is a small real molecule (RDKit-embedded template) chosen, rotated and jittered from the
molecule's own seed ``molecule_seed(seed, global index)``; the jitter depends on the sampler and
the step count, so samplers get different (but reproducible) metrics.  Load it as a plugin with
``stomax.bench.plugins.import_plugin(__file__)`` or ``stomax bench --plugin THIS_FILE``.
``STOMAX_FAKE_DELAY`` (seconds per molecule) slows it down for the kill / resume test.
It takes ``spacing=`` and reports the network calls per chain (``nfe``) like the real adapters.
The plugin also brings a sampler ``fake2call`` (DDIM's step, two network calls a step, like
``heun``) for the ``--nfe`` tests.
"""
from __future__ import annotations

import functools
import os
import time

import numpy as np

from stomax.adapter import Adapter
from stomax.hookspecs import hookimpl
from stomax.noise import molecule_seed
from stomax.samplers import Sampler, SamplerSpec

TEMPLATES = ("C", "N", "O", "CC", "CO", "C=O", "C#N", "CN", "CCO", "C=C", "OC=O", "CC#N", "NC=O", "CF")
SYMBOL_INDEX = {"H": 0, "C": 1, "N": 2, "O": 3, "F": 4}
N_MAX = 12


@functools.lru_cache(maxsize=1)
def templates():
    from rdkit import Chem
    from rdkit.Chem import AllChem

    out = []
    for smi in TEMPLATES:
        mol = Chem.AddHs(Chem.MolFromSmiles(smi))
        AllChem.EmbedMolecule(mol, randomSeed=7)
        AllChem.MMFFOptimizeMolecule(mol)
        pos = mol.GetConformer().GetPositions().astype(np.float64)
        types = np.array([SYMBOL_INDEX[a.GetSymbol()] for a in mol.GetAtoms()], dtype=np.int64)
        out.append((pos - pos.mean(0), types))
    return out


def jitter_scale(config: dict, n_steps, spacing: str = "uniform") -> float:
    """How sloppy this 'sampler' is: StoMax tidier than Markov, DDIM sloppier, fewer steps worse,
    other spacings a little tidier than uniform."""
    mean = config.get("mean", config.get("name"))
    base = {"stomax": 0.03, "markov": 0.07, "ddim": 0.12}.get(mean, 0.1)
    p = config.get("params", {})
    if "p_prime" in p:
        base = 0.03 + 0.04 * float(p["p_prime"])
    if "p_double_prime" in p:
        base = 0.12 - 0.05 * float(p["p_double_prime"])
    steps = 50 if n_steps is None else int(n_steps)
    tidier = {"uniform": 1.0, "logsnr": 0.8, "karras": 0.6}[spacing]
    return tidier * base * float(config.get("temperature", 1.0)) ** 0.5 * (50.0 / steps) ** 0.25


class FakeAdapter(Adapter):
    name = "benchfake"
    summary = "bench test double: jittered small molecules, deterministic per molecule"
    final_calls = 1  # the network calls a chain makes outside its steps (the final decode)

    def load_model(self, model_path=None, checkout=None, device="cpu"):
        if os.environ.get("STOMAX_FAKE_CHATTER"):  # talk like an upstream codebase does
            import sys
            import warnings

            print("alphas2 [9.99990000e-01 9.99988000e-01 ...]")
            sys.stderr.write("upstream stderr line\n")
            warnings.warn("\"is\" with a literal. Did you mean \"==\"?", SyntaxWarning)
        return {"path": model_path, "device": device}

    def describe_model(self, model):
        return {"dataset": "qm9", "checkpoint_sha256": "fake-checkpoint-v1", "upstream_commit": None,
                "model": "benchfake"}

    def sample_molecules(self, model, n_samples, sampler, *, n_steps=None, seed=0, first_index=0,
                         batch_size=100, progress=None, spacing="uniform"):
        delay = float(os.environ.get("STOMAX_FAKE_DELAY", "0") or 0)
        scale = jitter_scale(sampler.config(), n_steps, spacing)
        pos = np.zeros((n_samples, N_MAX, 3), np.float32)
        types = np.zeros((n_samples, N_MAX), np.int64)
        mask = np.zeros((n_samples, N_MAX), bool)
        tpl = templates()
        for k in range(n_samples):
            rng = np.random.default_rng(molecule_seed(seed, first_index + k))
            p, t = tpl[int(rng.integers(len(tpl)))]
            q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
            x = p @ q + rng.normal(scale=scale, size=p.shape)
            t = t.copy()
            if rng.random() < 0.05:
                t[int(rng.integers(len(t)))] = int(rng.integers(5))
            n = len(t)
            pos[k, :n], types[k, :n], mask[k, :n] = x, t, True
            if delay:
                time.sleep(delay)
            if progress is not None and ((k + 1) % batch_size == 0 or k + 1 == n_samples):
                progress(k + 1)
        steps = 50 if n_steps is None else int(n_steps)
        calls = sampler.calls(steps) if hasattr(sampler, "calls") else steps
        return {"positions": pos, "atom_types": types, "node_mask": mask, "nfe": calls + self.final_calls}


ADAPTER = FakeAdapter()


class TwoCallSampler(Sampler):
    """DDIM's rule, counted as two network calls per step (a stand-in for ``heun``)."""

    calls_per_step = 2

    def calls(self, n_steps: int) -> int:
        return 2 * int(n_steps)


def make_two_call(*, temperature=1.0):
    from stomax import family

    return TwoCallSampler("fake2call", family.gamma_ddim, mean="ddim", var="sde", temperature=temperature,
                          params={})


@hookimpl
def stomax_adapters():
    return [ADAPTER]


@hookimpl
def stomax_samplers():
    return [SamplerSpec("fake2call", "bench test double: DDIM, two calls per step", make_two_call,
                        {"temperature": "factor on the variance (1.0)"})]


# ------------------------------------------------------------------ the fake's own contract

def test_fake_is_deterministic_per_molecule_whatever_the_chunking():
    import stomax

    s = stomax.sampler("stomax")
    whole = ADAPTER.sample_molecules(None, 10, s, seed=3, first_index=0)
    a = ADAPTER.sample_molecules(None, 4, s, seed=3, first_index=0, batch_size=3)
    b = ADAPTER.sample_molecules(None, 6, s, seed=3, first_index=4, batch_size=5)
    for key in ("positions", "atom_types", "node_mask"):
        np.testing.assert_array_equal(whole[key], np.concatenate([a[key], b[key]]))
    other = ADAPTER.sample_molecules(None, 10, s, seed=4, first_index=0)
    assert not np.array_equal(whole["positions"], other["positions"])


def test_fake_molecules_are_scoreable_and_mostly_stable():
    import stomax
    from stomax.evaluate import evaluate

    out = ADAPTER.sample_molecules(None, 60, stomax.sampler("stomax"), seed=0)
    m = evaluate(out["positions"], out["atom_types"], out["node_mask"], dataset="qm9", n_jobs=1).metrics
    assert 0.4 < m["mol_stability"] <= 1.0
    assert m["validity"] > 0.5
