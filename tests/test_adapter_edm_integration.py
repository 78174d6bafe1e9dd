"""EDM adapter on the real upstream code (``STOMAX_EDM_REPO``), random weights, tiny sizes.

Exactness (SPEC 5, "Testing exactness"): a random EGNN is chaotic, so ``default`` vs native is
checked (a) step by step from the same z_t and seed, in float32 and float64, and (b) over full
chains with a tamed network (exact Gaussian eps plus a small bounded random-network term).
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

import stomax
import stomax.grid
import stomax.plugins
from stomax.noise import remove_mean
from stomax import compat
import upstream_models
from stomax_adapters import edm as edm_mod

pytestmark = pytest.mark.integration


@pytest.fixture(autouse=True, scope="module")
def one_thread(one_torch_thread):
    """Every test of this module runs torch on one thread (see conftest)."""


def batch(B=3, N=6, dtype=torch.float32):
    nm = torch.ones(B, N, 1, dtype=dtype)
    nm[0, 4:] = 0
    nm[1, 5:] = 0
    em = (nm.view(B, N, 1) * nm.view(B, 1, N) * (1 - torch.eye(N, dtype=dtype))).view(-1, 1)
    return nm, em


def random_zt(nm, width, seed=11):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(nm.shape[0], nm.shape[1], width, generator=g, dtype=nm.dtype) * nm
    return torch.cat([remove_mean(x[..., :3], nm), x[..., 3:]], 2)


def tame(model, data_var=0.25, scale=1e-3):
    """Replace ``model.phi`` by the exact eps of N(0, data_var) data plus ``scale * tanh`` of the
    random network (CoM-projected), so chains stay finite and comparable."""
    phi = model.phi

    def tamed(x, t, node_mask, edge_mask, context):
        out = phi(x, t, node_mask, edge_mask, context)
        eps = out[0] if isinstance(out, tuple) else out
        g = model.inflate_batch_array(model.gamma(t), x)
        a2, s2 = torch.sigmoid(-g), torch.sigmoid(g)
        exact = torch.sqrt(s2) * x / (a2 * data_var + s2)
        k = x.shape[-1]
        small = scale * torch.tanh(eps[..., :k])
        small = torch.cat([remove_mean(small[..., :3] * node_mask, node_mask), small[..., 3:] * node_mask], 2)
        new = torch.cat([(exact + small) * node_mask, eps[..., k:]], 2)
        return (new,) + tuple(out[1:]) if isinstance(out, tuple) else new

    model.phi = tamed
    return model


@pytest.fixture(scope="module")
def edm(request):
    from conftest import upstream_repo

    root = upstream_repo("edm")
    model, nodes_dist, info = upstream_models.build_model(root, upstream_models.tiny_args("edm", timesteps=1000))
    yield root, model, nodes_dist, info
    compat.forget_checkout(root)  # later tests importing `qm9` must not get this copy by accident


def rel(a, b):
    return ((a - b).abs().max() / a.abs().max()).item()


def test_claimed_and_patched(edm):
    root, model, _, _ = edm
    assert stomax.plugins.adapter_for(model).name == "edm"
    cls = type(model)
    orig = {k: cls.__dict__[k] for k in ("sample", "sample_p_zs_given_zt", "sample_chain")}
    with stomax.use(model, "stomax"):
        assert getattr(model.sample_p_zs_given_zt, "__stomax_patch__", False)
    assert all(cls.__dict__[k] is v for k, v in orig.items())
    assert "sample_p_zs_given_zt" not in vars(model)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_default_per_step_matches_native(edm, dtype):
    _, model, _, _ = edm
    old = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    model.to(dtype)
    try:
        nm, em = batch(dtype=dtype)
        zt = random_zt(nm, 3 + model.in_node_nf)
        worst = 0.0
        for t_int in (1000, 700, 300, 10, 1):
            s = torch.full((3, 1), t_int - 1) / 1000
            t = torch.full((3, 1), t_int) / 1000
            torch.manual_seed(t_int)
            native = model.sample_p_zs_given_zt(s, t, zt, nm, em, None)
            torch.manual_seed(t_int)
            with stomax.use(model, "default"):
                ours = model.sample_p_zs_given_zt(s, t, zt, nm, em, None)
            worst = max(worst, rel(native, ours))
    finally:
        model.to(torch.float32)
        torch.set_default_dtype(old)
    print(f"EDM default vs native per step ({dtype}): max rel diff {worst:.2e}")
    assert worst < (5e-6 if dtype == torch.float32 else 1e-13)


@pytest.mark.parametrize("name", ["stomax", "ddim", "interp"])
def test_other_samplers_per_step_are_the_family_formula(edm, name):
    _, model, _, _ = edm
    params = {"p_prime": 0.5} if name == "interp" else {}
    smp = stomax.sampler(name, **params)
    nm, em = batch()
    zt = random_zt(nm, 3 + model.in_node_nf)
    s, t = torch.full((3, 1), 499) / 1000, torch.full((3, 1), 500) / 1000
    torch.manual_seed(2)
    native = model.sample_p_zs_given_zt(s, t, zt, nm, em, None)
    torch.manual_seed(2)
    noise = model.sample_combined_position_feature_noise(3, zt.shape[1], nm)
    eps = model.phi(zt, t, nm, em, None)
    mu_t, sg_t = edm_mod.ADAPTER.schedule(model, t)
    mu_s, sg_s = edm_mod.ADAPTER.schedule(model, s)
    mu_t, sg_t, mu_s, sg_s = (v.view(3, 1, 1) for v in (mu_t, sg_t, mu_s, sg_s))
    want = smp.step(zt, eps, mu_t, sg_t, mu_s, sg_s, noise) * nm
    want = torch.cat([remove_mean(want[..., :3], nm), want[..., 3:]], 2)
    torch.manual_seed(2)
    with stomax.use(model, smp):
        ours = model.sample_p_zs_given_zt(s, t, zt, nm, em, None)
    d = rel(want, ours)
    print(f"EDM {smp.label()} per step vs family formula: rel diff {d:.2e}; "
          f"vs native {rel(native, ours):.2e}")
    assert d < 1e-6
    assert rel(native, ours) > 1e-3  # really a different rule


def test_default_full_chain_tamed_matches_native(edm):
    _, model, _, _ = edm
    root = edm[0]
    m, _, _ = upstream_models.build_model(root, upstream_models.tiny_args("edm", timesteps=1000), seed=1)
    tame(m)
    nm, em = batch()
    torch.manual_seed(4)
    x0, h0 = m.sample(3, 6, nm, em, None)
    torch.manual_seed(4)
    with stomax.use(m, "default"):
        x1, h1 = m.sample(3, 6, nm, em, None)
    d = (x0 - x1).abs().max().item()
    print(f"EDM default vs native, tamed 1000-step chain: max |diff| x {d:.2e} "
          f"(|x| max {x0.abs().max().item():.2f}), h identical: {torch.equal(h0['categorical'], h1['categorical'])}")
    assert d < 1e-4
    assert torch.equal(h0["integer"], h1["integer"]) and torch.equal(h0["categorical"], h1["categorical"])


def test_n_steps_option_stays_on_the_lattice(edm):
    _, model, _, _ = edm
    seen = []
    gamma = model.gamma

    class Spy(torch.nn.Module):
        def forward(self, t):
            seen.append(t.flatten()[0].item())
            return gamma(t)

    nm, em = batch()
    model.gamma = Spy()
    try:
        torch.manual_seed(0)
        with stomax.use(model, "stomax", options={"n_steps": 30}):
            x, h = model.sample(3, 6, nm, em, None)
    finally:
        model.gamma = gamma
    assert model.T == 1000
    ts = [v * 1000 for v in seen]
    assert max(abs(v - round(v)) for v in ts) < 1e-3
    steps = sorted({round(v) for v in ts}, reverse=True)
    assert steps == sorted(set(stomax.grid.lattice_grid(1000, 30)), reverse=True)
    assert torch.isfinite(x).all()


def test_geom_style_model_without_charges(edm):
    root = edm[0]
    m, _, info = upstream_models.build_model(root, upstream_models.tiny_args("edm", "geom", timesteps=20))
    assert not m.include_charges and m.in_node_nf == len(info["atom_decoder"])
    nm, em = batch()
    torch.manual_seed(0)
    x0, h0 = m.sample(3, 6, nm, em, None)
    torch.manual_seed(0)
    with stomax.use(m, "default"):
        x1, h1 = m.sample(3, 6, nm, em, None)
    torch.manual_seed(0)
    with stomax.use(m, "stomax"):
        x2, _ = m.sample(3, 6, nm, em, None)
    print(f"EDM GEOM-style (16 types, no charges) default vs native, 20 steps: max |diff| "
          f"{(x0 - x1).abs().max().item():.2e}")
    assert (x0 - x1).abs().max().item() < 1e-3 * max(1.0, x0.abs().max().item())
    assert torch.isfinite(x2).all() and (x2 - x0).abs().max() > 1e-3


def test_bench_methods_on_an_upstream_model_dir(edm, tmp_path):
    root = edm[0]
    args = upstream_models.tiny_args("edm", timesteps=20)
    m, _, _ = upstream_models.build_model(root, args, seed=3)
    upstream_models.save_model_dir(m, args, tmp_path / "model")
    ad = edm_mod.ADAPTER
    loaded = ad.load_model(tmp_path / "model", checkout=root)
    for k, v in m.state_dict().items():
        assert torch.equal(v, loaded.module.state_dict()[k])
    tame(loaded.module)  # a random EGNN is chaotic: batch-size round-off would grow over the chain
    smp = stomax.sampler("stomax")
    a = ad.sample_molecules(loaded, 5, smp, seed=5, batch_size=5)  # rng="per_molecule": the default
    b = ad.sample_molecules(loaded, 3, smp, seed=5, first_index=2, batch_size=2)
    assert a["positions"].shape == (5, 29, 3) and a["positions"].dtype == np.float32
    assert a["atom_types"].dtype == np.int64 and a["node_mask"].dtype == bool
    assert "charges" in a
    # per-molecule seeds: molecule i is the same whatever the batch it is sampled in
    assert np.array_equal(a["node_mask"][2:], b["node_mask"])
    assert np.allclose(a["positions"][2:], b["positions"], atol=1e-4)
    desc = ad.describe_model(loaded)
    assert desc["dataset"] == "qm9" and len(desc["checkpoint_sha256"]) == 64
    assert desc["upstream_commit"] is None or len(desc["upstream_commit"]) == 40


def test_n_steps_500_equals_edms_own_strided_sampler(edm):
    """``n_steps=500`` on T=1000 is the strided lattice grid: it reproduces EDM run with
    ``model.T = 500`` (its own 500-step sampler on the 1000-entry table)."""
    root = edm[0]
    m, _, _ = upstream_models.build_model(root, upstream_models.tiny_args("edm", timesteps=1000), seed=1)
    tame(m)
    nm, em = batch()
    m.T = 500
    torch.manual_seed(6)
    x0, h0 = m.sample(3, 6, nm, em, None)
    m.T = 1000
    torch.manual_seed(6)
    with stomax.use(m, "default", options={"n_steps": 500}):
        x1, h1 = m.sample(3, 6, nm, em, None)
    assert m.T == 1000
    d = (x0 - x1).abs().max().item()
    print(f"EDM default n_steps=500 vs EDM with T=500, tamed: max |diff| {d:.2e}")
    assert d < 1e-4 and torch.equal(h0["categorical"], h1["categorical"])


def test_hooks_drive_the_generic_loop(edm):
    """``predict_eps`` / ``schedule`` hooks: stomax's own loop (``stomax.loop.sample``) runs on
    EDM's network and schedule, on the 1/T lattice."""
    from stomax import loop
    from stomax.noise import GlobalNoise

    _, model, _, _ = edm
    nm, em = batch()
    torch.manual_seed(0)
    x_T = model.sample_combined_position_feature_noise(3, 6, nm)
    grid = [t / 1000 for t in stomax.grid.lattice_grid(1000, 10)]
    chain = loop.Chain(model, stomax.sampler("stomax"), noise=lambda like: GlobalNoise()(like, nm, 3),
                       context={"node_mask": nm, "edge_mask": em, "context": None},
                       project=loop.masked_projection(nm, 3))
    x = loop.sample(chain, x_T, grid)
    assert x.shape == x_T.shape and torch.isfinite(x).all()
    mu, sigma = stomax.plugins.get_plugin_manager().hook.schedule(model=model, t=0.5)
    assert abs(mu.item() ** 2 + sigma.item() ** 2 - 1) < 1e-5


def test_frames_from_the_patched_step_to_the_update_formula(edm):
    """The call chain from EDM's patched ``sample_p_zs_given_zt`` to the family formula: the
    adapter's step, the loop's step, the step hook (pluggy's dispatch), the sampler, the formula."""
    import inspect

    from stomax import family

    _, model, _, _ = edm
    nm, em = batch()
    zt = random_zt(nm, 3 + model.in_node_nf)
    seen = []
    real = family.family_step

    def spy(*a, **k):
        names = [(f.function, f.filename) for f in inspect.stack()[1:]]
        top = next(i for i, (fn, _) in enumerate(names) if fn == "sample_p_zs_given_zt")
        seen.append(names[:top + 1])
        return real(*a, **k)

    s, t = torch.full((3, 1), 499) / 1000, torch.full((3, 1), 500) / 1000
    try:
        family.family_step = spy
        with stomax.use(model, "stomax"):
            model.sample_p_zs_given_zt(s, t, zt, nm, em, None)
    finally:
        family.family_step = real
    chain = seen[0]
    ours = [fn for fn, f in chain if "pluggy" not in f]
    print("\npatched step -> formula:", " <- ".join(fn for fn, _ in chain))
    assert ours == ["step_output", "step", "step", "sample_p_zs_given_zt"]  # Sampler, hook, loop, adapter
    assert len(chain) - len(ours) <= 3  # pluggy's dispatch frames
