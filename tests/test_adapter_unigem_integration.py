"""UniGEM adapter on the real upstream code (``STOMAX_UNIGEM_REPO``), random weights, tiny sizes.

The README's QM9 model (``--model DGAP --atom_type_pred 1 --property_pred 1``, branch switch at
t*1000 < 10), shrunk.  Two exactness claims, each per step (same z_t and seed) and over full
tamed chains:

* ``default`` reproduces UniGEM's native sampler (``optimal_sampling = 0``);
* ``stomax`` with ``var="unigem_accurate"`` reproduces UniGEM's own ``--optimal_sampling 1``.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

import stomax
import stomax.grid
import stomax.plugins
from stomax import compat
import upstream_models
from stomax_adapters import unigem as unigem_mod
from test_adapter_edm_integration import batch, random_zt, rel, tame

pytestmark = pytest.mark.integration


@pytest.fixture(autouse=True, scope="module")
def one_thread(one_torch_thread):
    """Every test of this module runs torch on one thread (see conftest)."""


@pytest.fixture(scope="module")
def unigem():
    from conftest import upstream_repo

    root = upstream_repo("unigem")
    model, nodes_dist, info = upstream_models.build_model(root, upstream_models.tiny_args("unigem"), flavour="unigem")
    yield root, model
    compat.forget_checkout(root)  # EDM and UniGEM share top-level names (qm9, egnn, ...)


SAMPLERS = {
    "native": ("default", {}),
    "optimal": ("stomax", {"var": "unigem_accurate"}),
}


def test_claimed_by_unigem_not_edm(unigem):
    _, model = unigem
    assert stomax.plugins.adapter_for(model).name == "unigem"
    assert not stomax.plugins.get_adapter("edm").claims(model)
    assert unigem_mod.ADAPTER.coords_only(model)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("mode", ["native", "optimal"])
def test_per_step_matches_unigem(unigem, dtype, mode):
    _, model = unigem
    name, params = SAMPLERS[mode]
    old = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    model.to(dtype)
    model.optimal_sampling = int(mode == "optimal")
    try:
        nm, em = batch(dtype=dtype)
        zt = random_zt(nm, 3)
        worst = 0.0
        for t_int in (1000, 999, 700, 300, 10, 9, 1):  # 1000: UniGEM's fallback variance; < 10: branch 2
            s = torch.full((3, 1), t_int - 1) / 1000
            t = torch.full((3, 1), t_int) / 1000
            torch.manual_seed(t_int)
            native = model.sample_p_zs_given_zt(s, t, zt, nm, em, None)
            torch.manual_seed(t_int)
            with stomax.use(model, name, **params):
                ours = model.sample_p_zs_given_zt(s, t, zt, nm, em, None)
            assert ours.shape == native.shape == (3, 6, 3 + model.in_node_nf)
            assert torch.equal(ours[..., 3:], native[..., 3:])  # atom-type head passes through
            worst = max(worst, rel(native[..., :3], ours[..., :3]))
    finally:
        model.optimal_sampling = 0
        model.to(torch.float32)
        torch.set_default_dtype(old)
    print(f"UniGEM {mode} ({name} {params}) vs UniGEM per step ({dtype}): max rel diff {worst:.2e}")
    assert worst < (5e-6 if dtype == torch.float32 else 1e-13)


@pytest.mark.parametrize("mode", ["native", "optimal"])
def test_full_chain_tamed_matches_unigem(unigem, mode):
    root, _ = unigem
    name, params = SAMPLERS[mode]
    m, _, _ = upstream_models.build_model(root, upstream_models.tiny_args("unigem"), seed=2, flavour="unigem")
    tame(m)
    m.optimal_sampling = int(mode == "optimal")
    m.T = 200  # UniGEM's own strided loop (200 divides 1000): keeps the suite fast
    nm, em = batch()
    torch.manual_seed(8)
    x0, h0, _ = m.sample(3, 6, nm, em, None)
    m.optimal_sampling = 0
    torch.manual_seed(8)
    with stomax.use(m, name, **params):
        x1, h1, _ = m.sample(3, 6, nm, em, None)
    d = (x0 - x1).abs().max().item()
    same_types = torch.equal(h0["categorical"], h1["categorical"])
    print(f"UniGEM {mode}: stomax {name} {params} vs UniGEM, tamed 200-step chain: max |diff| x {d:.2e} "
          f"(|x| max {x0.abs().max().item():.2f}); atom types (t=0 head) identical: {same_types}")
    assert d < 1e-4 and same_types


def test_stomax_sde_differs_from_unigems_approximation(unigem):
    root, _ = unigem
    m, _, _ = upstream_models.build_model(root, upstream_models.tiny_args("unigem", timesteps=1000), seed=2,
                                    flavour="unigem")
    tame(m)
    m.T = 50
    nm, em = batch()
    out = {}
    for var in ("sde", "unigem", "unigem_accurate"):
        torch.manual_seed(1)
        with stomax.use(m, "stomax", var=var):
            out[var] = m.sample(3, 6, nm, em, None)[0]
        assert torch.isfinite(out[var]).all()
    assert (out["sde"] - out["unigem_accurate"]).abs().max() > 1e-4


def test_n_steps_keeps_the_branch_switch(unigem):
    _, model = unigem
    seen = []
    phi = model.phi

    def spy(x, t, *a, **k):
        seen.append(round(t.flatten()[0].item() * 1000, 3))
        return phi(x, t, *a, **k)

    model.phi = spy
    try:
        nm, em = batch()
        torch.manual_seed(0)
        with stomax.use(model, "stomax", options={"n_steps": 300}):
            x, h, _ = model.sample(3, 6, nm, em, None)
    finally:
        del model.phi
    assert seen[-1] == 0.0  # the native t = 0 decode (atom types)
    assert all(v == round(v) for v in seen)
    assert sorted(seen[:-1], reverse=True) == [float(v) for v in stomax.grid.lattice_grid(1000, 300)[:-1]]
    assert any(v < 10 for v in seen[:-1])  # the second branch runs before t = 0
    assert torch.isfinite(x).all()


def test_bench_methods(unigem, tmp_path):
    root, _ = unigem
    args = upstream_models.tiny_args("unigem", timesteps=10)
    m, _, _ = upstream_models.build_model(root, args, seed=3, flavour="unigem")
    upstream_models.save_model_dir(m, args, tmp_path / "model")
    ad = unigem_mod.ADAPTER
    loaded = ad.load_model(tmp_path / "model", checkout=root)
    res = ad.sample_molecules(loaded, 3, stomax.sampler("stomax", var="unigem_accurate"), batch_size=3)
    assert res["positions"].shape == (3, 29, 3) and res["atom_types"].dtype == np.int64
    assert ad.describe_model(loaded)["dataset"] == "qm9"
