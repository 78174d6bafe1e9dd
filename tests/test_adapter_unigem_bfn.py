"""UniGEM BFN variant (``sample_bfn`` / ``sample_bfn_optimal_sampling``) against a local
checkout (``STOMAX_UNIGEM_REPO``), tiny random-weight models.  Skipped, with the reason, when unset.

* ``default`` on the patched ``sample_bfn`` reproduces native ``sample_bfn`` (same seed);
* ``stomax`` with ``var="unigem"`` on the patched ``sample_bfn_optimal_sampling`` -- and on
  ``sample_bfn`` with ``bfn_flavour="optimal_sampling"`` -- reproduces the authors' unpatched
  ``sample_bfn_optimal_sampling`` (same seed), at any step count."""
from __future__ import annotations

import math

import pytest
import torch

import stomax
from stomax import bfn
from stomax_adapters import unigem_bfn

pytestmark = pytest.mark.integration

B, N = 2, 5


@pytest.fixture(scope="module")
def models():
    from conftest import upstream_repo
    from stomax import compat
    import upstream_models

    repo = upstream_repo("unigem")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    out = {}
    for head in (1, 0):  # with UniGEM's atom-type head (+ property head), and the charge BFN
        args = upstream_models.tiny_args("unigem", nf=16, n_layers=2, bfn_schedule=1, atom_type_pred=head,
                                   property_pred=head)
        out[head] = upstream_models.build_model(repo, args, flavour="unigem")[0]
    yield out
    torch.set_num_threads(threads)


def _masks():
    node_mask = torch.ones(B, N, 1)
    node_mask[1, 4:] = 0
    edge_mask = node_mask.view(B, N, 1) * node_mask.view(B, 1, N) * (1 - torch.eye(N)).unsqueeze(0)
    return node_mask, edge_mask.view(B * N * N, 1)


def _native(model, method, steps, seed):
    node_mask, edge_mask = _masks()
    torch.manual_seed(seed)
    from stomax import compat
    with torch.no_grad(), compat.cuda_on_cpu():  # upstream's gaussian_basis uses cuda:0
        return getattr(model, method)(B, N, node_mask, edge_mask, None, sample_steps=steps)


def _patched(model, method, steps, seed, sampler, **kw):
    node_mask, edge_mask = _masks()
    torch.manual_seed(seed)
    with stomax.use(model, sampler, **kw):
        return getattr(model, method)(B, N, node_mask, edge_mask, None, sample_steps=steps)


def _diff(a, b):
    (ta, sa), (tb, sb) = a, b
    assert torch.equal(sa, sb) and len(ta) == len(tb)
    return (max(float((p[0] - q[0]).abs().max()) for p, q in zip(ta, tb)),
            max(float((p[1].float() - q[1].float()).abs().max()) for p, q in zip(ta, tb)))


def _tame(model):
    """Exact Gaussian x0 (N(0,1) coordinates) + 0.01 tanh(random linear), for long chains."""
    g = torch.Generator().manual_seed(0)
    W = torch.randn(3, 3, generator=g)
    H = torch.randn(3, 7, generator=g)
    s1 = float(model.sigma1_coord)

    def fwd(t, x, h, node_mask, edge_mask, context):
        bs, n, _ = x.shape
        gam = (1 - torch.pow(torch.tensor(s1), 2 * t)).view(bs, 1, 1)
        eps = x * torch.sqrt((1 - gam) / gam) + 0.01 * torch.tanh(x @ W)
        coord_final = (x + eps) * node_mask
        h_final = torch.tanh(x @ H).view(bs * n, -1)
        out = (h_final, coord_final, h_final)
        return out + (torch.zeros(bs, 1),) if model.property_pred else out

    model.dynamics._bfnforward = fwd
    return model


@pytest.mark.parametrize("head", [1, 0])
@pytest.mark.parametrize("steps", [10, 50])
def test_default_reproduces_native_sample_bfn(models, head, steps):
    m = models[head]
    dx, dh = _diff(_native(m, "sample_bfn", steps, 4), _patched(m, "sample_bfn", steps, 4, "default"))
    print(f"\nUniGEM sample_bfn ({'atom-type head' if head else 'charge BFN'}), {steps} steps: "
          f"default vs native max|diff| coords {dx:.3g}, types/charges {dh:.3g}")
    assert dx < 2e-5 and dh < 1e-5


@pytest.mark.parametrize("head", [1, 0])
@pytest.mark.parametrize("steps", [10, 50, 7])
def test_stomax_unigem_reproduces_optimal_sampling(models, head, steps):
    m = models[head]
    nat = _native(m, "sample_bfn_optimal_sampling", steps, 9)
    pat = _patched(m, "sample_bfn_optimal_sampling", steps, 9, "stomax", var="unigem")
    dx, dh = _diff(nat, pat)
    via = _patched(m, "sample_bfn", steps, 9, "stomax", var="unigem",
                   options={"bfn_flavour": "optimal_sampling"})
    dx2, _ = _diff(nat, via)
    print(f"\nUniGEM optimal_sampling ({'atom-type head' if head else 'charge BFN'}), {steps} steps: "
          f"stomax(var=unigem) vs authors' max|diff| coords {dx:.3g} (via sample_bfn {dx2:.3g}), "
          f"types/charges {dh:.3g}")
    assert dx < 2e-5 and dx2 < 2e-5 and dh < 1e-5


def test_long_chains_tamed(models):
    m = _tame(models[1])
    try:
        d_nat = _diff(_native(m, "sample_bfn", 1000, 1), _patched(m, "sample_bfn", 1000, 1, "default"))[0]
        d_opt = _diff(_native(m, "sample_bfn_optimal_sampling", 1000, 1),
                      _patched(m, "sample_bfn_optimal_sampling", 1000, 1, "stomax", var="unigem"))[0]
    finally:
        del m.dynamics._bfnforward
    print(f"\nUniGEM tamed, 1000 steps: sample_bfn default max|diff| {d_nat:.3g}; "
          f"optimal_sampling stomax(var=unigem) max|diff| {d_opt:.3g}")
    assert d_nat < 1e-4 and d_opt < 1e-4


def test_points_registered_and_restored(models):
    from stomax_adapters.unigem import ADAPTER

    m = models[1]
    cls = type(m)
    attrs = {p.attribute for p in ADAPTER.patch_points(cls)}
    assert {"sample_bfn", "sample_bfn_optimal_sampling"} <= attrs
    before = {a: cls.__dict__[a] for a in ("sample_bfn", "sample_bfn_optimal_sampling")}
    with stomax.use(cls, "ddim"):
        assert cls.__dict__["sample_bfn"] is not before["sample_bfn"]
        traj, _ = m.sample_bfn(B, N, *_masks(), None, sample_steps=8)
        assert float(traj[-1][0].abs().max()) > 1e-3  # DDIM moves thanks to the posterior first step
    assert {a: cls.__dict__[a] for a in before} == before


def test_refusals_and_other_samplers(models):
    m = models[0]
    with pytest.raises(stomax.SamplerValueError, match="unigem_accurate"):
        _patched(m, "sample_bfn", 5, 0, "stomax", var="unigem_accurate")
    with pytest.raises(stomax.SamplerValueError, match="bfn_flavour"):
        _patched(m, "sample_bfn", 5, 0, "stomax", options={"bfn_flavour": "nope"})
    for name, kw in (("stomax", {}), ("markov", {}), ("interp", {"p_prime": 0.5})):
        traj, _ = _patched(m, "sample_bfn", 12, 0, name, **kw)
        assert torch.isfinite(traj[-1][0]).all()
        assert not math.isnan(float(traj[-1][1].float().sum()))
    traj, _ = _patched(m, "sample_bfn", 6, 0, stomax.sampler("stomax"), rng="per_molecule")
    assert len(traj) == 7


def test_sample_molecules_bfn(models, tmp_path):
    """UniGEMAdapter.sample_molecules on a BFN model goes through unigem_bfn.sample_molecules:
    arrays in the bench format, every molecule of each batch kept, batch-independent seeds."""
    import numpy as np

    import upstream_models
    from stomax_adapters.unigem import ADAPTER

    m = models[1]
    args = upstream_models.tiny_args("unigem", nf=16, n_layers=2, bfn_schedule=1)
    upstream_models.save_model_dir(m, args, tmp_path / "model")
    from conftest import upstream_repo
    loaded = ADAPTER.load_model(tmp_path / "model", checkout=upstream_repo("unigem"))
    s = stomax.sampler("stomax")
    a = ADAPTER.sample_molecules(loaded, 3, s, n_steps=4, batch_size=2, seed=1)
    b = ADAPTER.sample_molecules(loaded, 3, s, n_steps=4, batch_size=3, seed=1)
    assert a["positions"].shape[0] == 3 and a["positions"].dtype == np.float32
    assert a["node_mask"].dtype == bool and a["atom_types"].dtype == np.int64
    assert (a["node_mask"].sum(1) > 0).all()
    np.testing.assert_allclose(a["positions"], b["positions"], atol=1e-5)
