"""Patch mechanics of the EDM / UniGEM adapters on small fake models (no upstream checkout).

The fakes have EDM's method names and call pattern (``sample`` loops ``s = t - 1/T`` calling
``sample_p_zs_given_zt``; ``gamma`` a 1/T lookup table with ``round(t*T)``; zero-CoM noise from
``sample_combined_position_feature_noise``) and a native step written from EDM's closed form.
"""
from __future__ import annotations

import sys
import types

import pytest
import torch

import stomax
from stomax import family
from stomax.errors import PatchError, SamplerValueError
from stomax.noise import remove_mean
from stomax_adapters import edm as edm_mod
from stomax_adapters import unigem as unigem_mod

FAKE_SRC = '''
import torch
import torch.nn.functional as F


class Table(torch.nn.Module):
    def __init__(self, T):
        super().__init__()
        self.timesteps = T
        t = torch.linspace(0, 1, T + 1, dtype=torch.float64)
        a2 = (1 - 2e-5) * (1 - t ** 2) ** 2 + 1e-5
        self.gamma = torch.nn.Parameter(torch.log(1 - a2) - torch.log(a2), requires_grad=False)

    def forward(self, t):
        return self.gamma[torch.round(t * self.timesteps).long()]


class EnVariationalDiffusion(torch.nn.Module):
    def __init__(self, T=20, in_node_nf=6, coords_only=False):
        super().__init__()
        self.T, self.n_dims, self.in_node_nf = T, 3, in_node_nf
        self.gamma = Table(T)
        self.lin = torch.nn.Linear(3 + in_node_nf + 1, 3 + in_node_nf, dtype=torch.float64)
        self.coords_only = coords_only
        self.seen_t = []

    def inflate_batch_array(self, a, target):
        return a.view((a.size(0),) + (1,) * (target.dim() - 1))

    def sigma(self, g, target_tensor):
        return self.inflate_batch_array(torch.sqrt(torch.sigmoid(g)), target_tensor)

    def alpha(self, g, target_tensor):
        return self.inflate_batch_array(torch.sqrt(torch.sigmoid(-g)), target_tensor)

    def _center(self, x, m):
        return x - (x * m).sum(1, keepdim=True) / m.sum(1, keepdim=True) * m

    def phi(self, x, t, node_mask, edge_mask, context):
        self.seen_t.append(float(t.flatten()[0]))
        B, N, D = x.shape
        if D == 3:
            x = torch.cat([x, torch.ones(B, N, self.in_node_nf, dtype=x.dtype) * node_mask], 2)
        inp = torch.cat([x, t.view(B, 1, 1).expand(B, N, 1).to(x.dtype)], 2)
        out = torch.tanh(self.lin(inp)) * node_mask
        out = torch.cat([self._center(out[..., :3], node_mask), out[..., 3:]], 2)
        return (out, None) if self.coords_only else out

    def sample_combined_position_feature_noise(self, n_samples, n_nodes, node_mask):
        zx = self._center(torch.randn(n_samples, n_nodes, 3, dtype=torch.float64) * node_mask, node_mask)
        zh = torch.randn(n_samples, n_nodes, self.in_node_nf, dtype=torch.float64) * node_mask
        return zx if self.coords_only else torch.cat([zx, zh], 2)

    def sample_p_zs_given_zt(self, s, t, zt, node_mask, edge_mask, context, fix_noise=False, **kw):
        gs, gt = self.gamma(s), self.gamma(t)
        s2ts = self.inflate_batch_array(-torch.expm1(F.softplus(gs) - F.softplus(gt)), zt)
        ats = self.inflate_batch_array(torch.exp(0.5 * (F.logsigmoid(-gt) - F.logsigmoid(-gs))), zt)
        ss, st = self.sigma(gs, zt), self.sigma(gt, zt)
        out = self.phi(zt, t, node_mask, edge_mask, context)
        eps = out[0][..., :3] if self.coords_only else out
        mu = zt / ats - (s2ts / ats / st) * eps
        zs = mu + torch.sqrt(s2ts) * ss / st * self.sample_combined_position_feature_noise(
            zt.size(0), zt.size(1), node_mask)
        zs = torch.cat([self._center(zs[..., :3], node_mask), zs[..., 3:]], 2)
        return torch.cat([zs, out[0][..., 3:]], 2) if self.coords_only else zs

    @torch.no_grad()
    def sample(self, n_samples, n_nodes, node_mask, edge_mask, context, fix_noise=False):
        z = self.sample_combined_position_feature_noise(n_samples, n_nodes, node_mask)
        for s in reversed(range(0, self.T)):
            s_array = torch.full((n_samples, 1), fill_value=s) / self.T
            t_array = torch.full((n_samples, 1), fill_value=s + 1) / self.T
            z = self.sample_p_zs_given_zt(s_array, t_array, z[..., :3] if self.coords_only else z,
                                          node_mask, edge_mask, context)
        return z, self.sample_combined_position_feature_noise(n_samples, n_nodes, node_mask)


class Fork(EnVariationalDiffusion):
    """UniGEM-style: coordinates only, phi returns a tuple, has sample_bfn."""
    def __init__(self, T=20):
        super().__init__(T, coords_only=True)
        self.atom_type_pred = True

    def sample_bfn(self, *a, **k):
        raise NotImplementedError
'''


def _fake_module(name: str):
    mod = types.ModuleType(name)
    sys.modules[name] = mod
    exec(compile(FAKE_SRC, f"<{name}>", "exec"), mod.__dict__)
    return mod


@pytest.fixture(scope="module")
def fake():
    mod = _fake_module("stomax_fake_edm.equivariant_diffusion.en_diffusion")
    Fork = mod.Fork
    Fork.__name__ = "EnVariationalDiffusion"  # UniGEM's class has EDM's name
    yield mod
    sys.modules.pop("stomax_fake_edm.equivariant_diffusion.en_diffusion", None)


def _batch(B=3, N=5, dtype=torch.float64):
    nm = torch.ones(B, N, 1, dtype=dtype)
    nm[0, 3:] = 0
    nm[1, 4:] = 0
    em = (nm.view(B, N, 1) * nm.view(B, 1, N) * (1 - torch.eye(N, dtype=dtype))).view(-1, 1)
    return nm, em


def _zt(model, nm, width):
    torch.manual_seed(5)
    x = torch.randn(nm.shape[0], nm.shape[1], width, dtype=torch.float64) * nm
    return torch.cat([remove_mean(x[..., :3], nm), x[..., 3:]], 2)


def test_claims_tell_edm_from_the_unigem_fork(fake):
    m, f = fake.EnVariationalDiffusion(), fake.Fork()
    assert edm_mod.ADAPTER.claims(m) and not edm_mod.ADAPTER.claims(f)
    assert unigem_mod.ADAPTER.claims(f) and not unigem_mod.ADAPTER.claims(m)
    from stomax.plugins import adapter_for
    assert adapter_for(m).name == "edm" and adapter_for(type(f)).name == "unigem"


def test_default_step_matches_native_closed_form(fake):
    model = fake.EnVariationalDiffusion()
    nm, em = _batch()
    zt = _zt(model, nm, 9)
    worst = 0.0
    for t_int in (20, 13, 5, 1):
        s = torch.full((3, 1), t_int - 1) / 20
        t = torch.full((3, 1), t_int) / 20
        torch.manual_seed(t_int)
        native = model.sample_p_zs_given_zt(s, t, zt, nm, em, None)
        torch.manual_seed(t_int)
        with stomax.use(model, "default"):
            ours = model.sample_p_zs_given_zt(s, t, zt, nm, em, None)
        worst = max(worst, ((native - ours).abs().max() / native.abs().max()).item())
        assert torch.equal(ours * (1 - nm), torch.zeros_like(ours))
    print(f"fake EDM default vs native per step, float64: max rel diff {worst:.2e}")
    assert worst < 1e-13


def test_full_chain_default_matches_native_and_restores(fake):
    model = fake.EnVariationalDiffusion()
    nm, em = _batch()
    before = type(model).__dict__["sample_p_zs_given_zt"]
    torch.manual_seed(0)
    native, _ = model.sample(3, 5, nm, em, None)
    torch.manual_seed(0)
    with stomax.use(type(model), "default"):
        assert type(model).__dict__["sample_p_zs_given_zt"] is not before
        ours, _ = model.sample(3, 5, nm, em, None)
    assert type(model).__dict__["sample_p_zs_given_zt"] is before
    d = (native - ours).abs().max().item()
    print(f"fake EDM default vs native, 20-step chain: max |diff| {d:.2e}")
    assert d < 1e-12


def test_stomax_step_is_the_family_formula(fake):
    model = fake.EnVariationalDiffusion()
    nm, em = _batch()
    zt = _zt(model, nm, 9)
    s, t = torch.full((3, 1), 11) / 20, torch.full((3, 1), 12) / 20
    for name in ("stomax", "ddim", "markov"):
        torch.manual_seed(3)
        noise = model.sample_combined_position_feature_noise(3, 5, nm)
        gs, gt = model.gamma(s).view(3, 1, 1), model.gamma(t).view(3, 1, 1)
        mu_s, mu_t = torch.sqrt(torch.sigmoid(-gs)), torch.sqrt(torch.sigmoid(-gt))
        sg_s, sg_t = torch.sqrt(torch.sigmoid(gs)), torch.sqrt(torch.sigmoid(gt))
        eps = model.phi(zt, t, nm, em, None)
        g = {"stomax": 0 * sg_s, "ddim": sg_s, "markov": mu_t * sg_s ** 2 / (mu_s * sg_t)}[name]
        var = 2 * sg_t * (sg_s - g)
        want = mu_s * (zt - sg_t * eps) / mu_t + g * eps + torch.sqrt(var) * noise
        want = torch.cat([remove_mean(want[..., :3] * nm, nm), want[..., 3:] * nm], 2)
        torch.manual_seed(3)
        with stomax.use(model, name):
            got = model.sample_p_zs_given_zt(s, t, zt, nm, em, None)
        assert (got - want).abs().max().item() < 1e-12, name


def test_n_steps_runs_on_the_lattice(fake):
    model = fake.EnVariationalDiffusion(T=20)
    nm, em = _batch()
    model.seen_t.clear()
    with stomax.use(model, "stomax", options={"n_steps": 7}):
        model.sample(3, 5, nm, em, None)
    assert model.T == 20
    seen = [round(t * 20, 5) for t in model.seen_t]
    assert len(seen) == 7
    assert all(abs(v - round(v)) < 1e-5 for v in seen), seen  # every network t on the 1/T lattice
    assert seen[0] == 20.0 and sorted(seen, reverse=True) == seen
    with pytest.raises(SamplerValueError):
        with stomax.use(model, "stomax", options={"n_steps": 40}):
            model.sample(3, 5, nm, em, None)


def test_per_molecule_noise_does_not_depend_on_the_batch(fake):
    model = fake.EnVariationalDiffusion()
    nm, em = _batch(4, 5)
    nm[:] = 1
    em = (nm.view(4, 5, 1) * nm.view(4, 1, 5) * (1 - torch.eye(5, dtype=nm.dtype))).view(-1, 1)
    s = stomax.sampler("stomax")
    with stomax.use(model, s, rng="per_molecule", seed=7) as active:
        big, _ = model.sample(4, 5, nm, em, None)
        assert active.molecules_seen == 4
    with stomax.use(model, s, rng="per_molecule", seed=7) as active:
        active.molecules_seen = 2
        part, _ = model.sample(2, 5, nm[:2], em[:50], None)
    assert torch.allclose(big[2:], part, atol=1e-12)
    # an instance's own noise function is put back after a per-molecule block
    own = model.sample_combined_position_feature_noise
    model.sample_combined_position_feature_noise = own
    with stomax.use(model, s, rng="per_molecule", seed=7):
        model.sample(2, 5, nm[:2], em[:50], None)
    assert vars(model)["sample_combined_position_feature_noise"] is own
    del model.sample_combined_position_feature_noise


def test_unigem_fork_diffuses_coordinates_only(fake):
    model = fake.Fork()
    nm, em = _batch()
    zt = _zt(model, nm, 3)
    s, t = torch.full((3, 1), 9) / 20, torch.full((3, 1), 10) / 20
    torch.manual_seed(1)
    native = model.sample_p_zs_given_zt(s, t, zt, nm, em, None, yt=None, ys=None, pesudo_context=None)
    torch.manual_seed(1)
    with stomax.use(model, "default"):
        ours = model.sample_p_zs_given_zt(s, t, zt, nm, em, None, yt=None, ys=None, pesudo_context=None)
    assert ours.shape == native.shape == (3, 5, 9)
    assert (ours - native).abs().max().item() < 1e-12
    with stomax.use(model, "default"):
        with pytest.raises(PatchError, match="guidance"):
            model.sample_p_zs_given_zt(s, t, zt, nm, em, None, pesudo_context=torch.zeros(3))


def test_unigem_accurate_rule_is_unigems_formula():
    """The rule against UniGEM's expression written out (polynomial_2, dt = 1/1000)."""
    T = 1000
    for t_int in (1000, 999, 990, 700, 300, 10, 1):
        t, s = torch.tensor(t_int / T, dtype=torch.float64), torch.tensor((t_int - 1) / T, dtype=torch.float64)
        a2 = lambda u: (1 - 2e-5) * (1 - u ** 2) ** 2 + 1e-5  # noqa: E731
        al_t, al_s = a2(t).sqrt(), a2(s).sqrt()
        sg_t, sg_s = (1 - a2(t)).sqrt(), (1 - a2(s)).sqrt()
        sq = 2 * sg_t ** 2 * (al_s + (-2 * t) * (t - s)) / al_t - 2 * sg_t * (2 * t * (1 - t ** 2) / sg_t) * (t - s)
        want = sq if sq > 0 else 2 * sg_t * sg_s
        got = family.VARIANCE_RULES["unigem_accurate"](sg_t, sg_s, torch.tensor(0.0, dtype=torch.float64),
                                                       mu_t=al_t, mu_s=al_s, t=t, s=s)
        assert torch.equal(got, want), t_int
    smp = stomax.sampler("stomax", var="unigem_accurate")
    with pytest.raises(SamplerValueError, match="needs the model times"):
        smp.coefficients(al_t, sg_t, al_s, sg_s)


def test_verify_checkout_tells_the_forks_apart(tmp_path, fake):
    def make(root, fork):
        for rel in edm_mod.ADAPTER.checkout_markers:
            p = root / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_text("")
        src = "\n".join(edm_mod.ADAPTER.patch_markers) + ("\n    def sample_bfn(self):\n" if fork else "\n")
        (root / edm_mod.ADAPTER.module_file).write_text(src)
        return root

    e, u = make(tmp_path / "edm", False), make(tmp_path / "uni", True)
    assert edm_mod.ADAPTER.verify_checkout(e) == e.resolve()
    assert unigem_mod.ADAPTER.verify_checkout(u) == u.resolve()
    with pytest.raises(PatchError, match="UniGEM"):
        edm_mod.ADAPTER.verify_checkout(u)
    with pytest.raises(PatchError):
        unigem_mod.ADAPTER.verify_checkout(e)


def test_use_by_adapter_name_patches_the_imported_class(fake):
    model = fake.EnVariationalDiffusion()
    with stomax.use("edm", "stomax") as active:
        cls = edm_mod.ADAPTER.default_target()
        assert edm_mod.ADAPTER.claims(cls) and active.adapter.name == "edm"
        assert getattr(cls.sample_p_zs_given_zt, "__stomax_patch__", False)
    assert not getattr(type(model).sample_p_zs_given_zt, "__stomax_patch__", False)
    uni = types.ModuleType("stomax_fake_unigem.equivariant_diffusion.en_diffusion")
    uni.EnVariationalDiffusion = fake.Fork  # UniGEM's module: same module and class names
    sys.modules[uni.__name__] = uni
    try:
        with stomax.use("unigem", "stomax", var="unigem_accurate"):
            assert getattr(fake.Fork.sample_p_zs_given_zt, "__stomax_patch__", False)
            assert not getattr(vars(fake.EnVariationalDiffusion)["sample_p_zs_given_zt"], "__stomax_patch__", False)
    finally:
        del sys.modules[uni.__name__]
