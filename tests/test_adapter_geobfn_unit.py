"""GeoBFN / BFN mapping tests that need no upstream checkout: the schedule, the mapping of the
Bayesian update onto the family, the t = 0 traps, options, the torch_scatter stand-in."""
from __future__ import annotations

import math
import sys
import types
import warnings

import pytest
import torch

import stomax
from stomax.errors import SamplerValueError, StomaxWarning
from stomax import bfn
from stomax import compat
from stomax_adapters import geobfn
from stomax.loop import eps_from_x0
from stomax.samplers import Coefficients


# ------------------------------------------------------------------------------ schedule

def test_bfn_schedule_endpoints_and_values():
    assert bfn.bfn_schedule(0.0, 0.001) == (0.0, 0.0)
    mu1, s1 = bfn.bfn_schedule(1.0, 0.001)
    assert mu1 == pytest.approx(1 - 1e-6, abs=1e-15)
    assert s1 == pytest.approx(math.sqrt((1 - 1e-6) * 1e-6), rel=1e-12)
    for t in (0.1, 0.5, 0.9):
        mu, s = bfn.bfn_schedule(t, 0.15)
        assert mu == pytest.approx(1 - 0.15 ** (2 * t), rel=1e-14)
        assert s == pytest.approx(math.sqrt(mu * (1 - mu)), rel=1e-14)


def test_sigma_rises_then_falls_but_snr_increases():
    grid = bfn.uniform_grid(100)
    sig = [bfn.bfn_schedule(t, 0.001)[1] for t in grid]
    assert max(sig) > sig[1] and max(sig) > sig[-1]  # not monotone: "sigma decreases" is wrong
    bfn.check_bfn_grid(grid, (0.001, 0.15))  # but the SNR strictly increases


def test_grid_checks():
    with pytest.raises(SamplerValueError):
        bfn.check_bfn_grid([0.0, 0.5, 0.5, 1.0], (0.001,))
    with pytest.raises(SamplerValueError):
        bfn.check_bfn_grid([1.0, 0.5, 0.0], (0.001,))
    with pytest.raises(SamplerValueError):
        bfn.check_bfn_grid([0.0, 0.5], (0.001,))
    with pytest.raises(SamplerValueError):
        bfn.uniform_grid(0)
    assert bfn.check_bfn_grid([0.0, 0.2, 0.7, 1.0], (0.001, 0.15)) == [0.0, 0.2, 0.7, 1.0]


@pytest.mark.parametrize("sigma1,n", [(0.001, 10), (0.001, 1000), (0.15, 50)])
def test_bayesian_update_is_markov_posterior(sigma1, n):
    """BFN's update mu_s = (rho_t mu_t + alpha y)/rho_s, y ~ N(x0, 1/alpha), alpha = rho_s - rho_t,
    equals the family's markov mean + posterior variance (float64, every step of the grid)."""
    s = stomax.sampler("default")
    grid = bfn.uniform_grid(n)
    for t, u in zip(grid[:-1], grid[1:]):
        rho_t, rho_s = sigma1 ** (-2 * t), sigma1 ** (-2 * u)
        alpha = rho_s - rho_t
        mu_t, sig_t = bfn.bfn_schedule(t, sigma1)
        mu_s, sig_s = bfn.bfn_schedule(u, sigma1)
        gamma, var = (float(v) for v in s.coefficients(mu_t, sig_t, mu_s, sig_s))
        # mean weight on x_t: gamma / sigma_t == rho_t / rho_s ; on x0: mu_s - gamma mu_t / sigma_t
        w_x = gamma / sig_t if sig_t > 0 else 0.0
        assert w_x == pytest.approx(rho_t / rho_s if t > 0 else 0.0, rel=1e-9, abs=1e-15)
        assert mu_s - w_x * mu_t == pytest.approx(alpha / rho_s, rel=1e-8)
        assert var == pytest.approx(alpha / rho_s ** 2, rel=1e-7)


def test_eps_from_x0_is_zero_at_prior_and_roundtrips():
    x0 = torch.randn(5, 3, dtype=torch.float64)
    assert torch.equal(eps_from_x0(torch.zeros(5, 3, dtype=torch.float64), x0, 0.0, 0.0),
                       torch.zeros(5, 3, dtype=torch.float64))
    mu, sig = bfn.bfn_schedule(0.3, 0.001)
    eps = torch.randn(5, 3, dtype=torch.float64)
    x_t = mu * x0 + sig * eps
    assert torch.allclose(eps_from_x0(x_t, x0, mu, sig), eps, atol=1e-10)
    # per-channel coefficient tensors (a [coordinates | charge] state): 0 only where sigma_t = 0
    both = torch.tensor([[mu, 0.0]], dtype=torch.float64), torch.tensor([[sig, 0.0]], dtype=torch.float64)
    got = eps_from_x0(torch.cat([x_t[:, :1], x_t[:, :1]], 1), torch.cat([x0[:, :1], x0[:, :1]], 1), *both)
    assert torch.allclose(got[:, 0], eps[:, 0], atol=1e-10) and torch.equal(got[:, 1], torch.zeros(5, dtype=torch.float64))


# --------------------------------------------------------------------------- the t = 0 traps

def test_first_step_variances_at_prior():
    """At sigma_t = 0: sde and unigem variances are 0, ddim's always; markov+posterior is sigma_s^2."""
    mu_s, sig_s = bfn.bfn_schedule(0.1, 0.001)
    for name, kw in (("stomax", {}), ("markov", {}), ("ddim", {}), ("stomax", {"var": "unigem"})):
        _, var = stomax.sampler(name, **kw).coefficients(0.0, 0.0, mu_s, sig_s)
        assert float(var) == 0.0
    _, var = stomax.sampler("default").coefficients(0.0, 0.0, mu_s, sig_s)
    assert float(var) == pytest.approx(sig_s ** 2)


def test_first_step_sampler_policy():
    mu_s, sig_s = bfn.bfn_schedule(0.1, 0.001)
    ddim = stomax.sampler("ddim")
    at_prior = Coefficients(0.0, 0.0, mu_s, sig_s)
    rep = bfn.first_step_rule({})(ddim, at_prior)
    assert rep.mean == "markov" and rep.var == "posterior"
    later = Coefficients(*bfn.bfn_schedule(0.1, 0.001), *bfn.bfn_schedule(0.2, 0.001))
    stomax_sde = stomax.sampler("stomax")
    assert bfn.first_step_rule({})(stomax_sde, later) is stomax_sde  # variance > 0: kept
    native = stomax.sampler("default")
    assert bfn.first_step_rule({})(native, at_prior) is native
    with pytest.warns(StomaxWarning, match="never moves"):
        assert bfn.first_step_rule({"first_step": "family"})(ddim, at_prior) is ddim
    with pytest.raises(SamplerValueError):
        bfn.first_step_rule({"first_step": "nonsense"})


# a stand-in "bfn4MolEGNN" (no checkout): an equivariant exact-Gaussian x0 predictor
_FAKE = types.ModuleType("stomax_fake_geobfn.bfn_base")


class _FakeBFN(torch.nn.Module):
    def __init__(self, v=1.0):
        super().__init__()
        self.device = "cpu"
        self.sigma1_coord = torch.tensor(0.001, dtype=torch.float32)
        self.sigma1_charges = torch.tensor(0.15, dtype=torch.float32)
        self.t_min = 1e-4
        self.sample_steps = 20
        self.charge_discretised_loss = False
        self.v = v

    def zero_center_of_mass(self, x, segment_ids):
        n = int(segment_ids.max()) + 1
        sums = torch.zeros(n, x.shape[1], dtype=x.dtype).index_add_(0, segment_ids, x)
        cnt = torch.zeros(n, dtype=x.dtype).index_add_(0, segment_ids, torch.ones_like(x[:, 0]))
        return x - (sums / cnt[:, None])[segment_ids]

    def interdependency_modeling(self, time, mu_charge_t, mu_pos_t, gamma_coord, gamma_charge,
                                 edge_index, edge_attr=None, segment_ids=None, inference=False):
        # E[x0 | mu] for x0 ~ N(0, v): mu v / (gamma v + 1 - gamma): 0 at the all-zero prior
        x0 = mu_pos_t * self.v / (gamma_coord * self.v + 1 - gamma_coord)
        h0 = mu_charge_t * 0.1 / (gamma_charge * 0.1 + 1 - gamma_charge)
        return x0, h0


_FakeBFN.__name__ = "bfn4MolEGNN"
_FakeBFN.__qualname__ = "bfn4MolEGNN"
_FakeBFN.__module__ = _FAKE.__name__
_FAKE.bfn4MolEGNN = _FakeBFN
sys.modules[_FAKE.__name__] = _FAKE


def _run(model, sampler, steps=20, seed=0, options=None, **kw):
    seg = torch.tensor([0] * 4 + [1] * 6)
    torch.manual_seed(seed)
    with stomax.use(model, sampler, options=options or {}, **kw):
        return model(10, None, sample_steps=steps, segment_ids=seg), seg


def test_fake_is_claimed_and_patched_forward_restored():
    m = _FakeBFN()
    assert geobfn.ADAPTER.claims(m) and geobfn.ADAPTER.claims(_FakeBFN)
    before = _FakeBFN.__dict__.get("forward")
    traj, _ = _run(m, "default", steps=5)
    assert len(traj) == 6 and traj[-1][0].shape == (10, 3) and traj[-1][1].shape == (10, 1)
    assert _FakeBFN.__dict__.get("forward") is before and "forward" not in m.__dict__


def test_ddim_default_first_step_moves_and_family_warns():
    m = _FakeBFN()
    traj, seg = _run(m, "ddim", steps=20)
    x = traj[-1][0]
    assert float(x.abs().max()) > 0.1  # not every atom at the origin
    with pytest.warns(StomaxWarning):
        traj2, _ = _run(m, "ddim", steps=20, options={"first_step": "family"})
    assert float(traj2[-1][0].abs().max()) == 0.0  # the documented trap, with warnings


def test_sde_first_step_uses_posterior_by_default():
    """stomax+sde: the first step out of the prior is the posterior draw (same noise as native),
    so the first move equals native's first move exactly."""
    m = _FakeBFN()
    seen = []
    orig = m.interdependency_modeling

    def rec(**kw):
        seen.append(kw["mu_pos_t"].clone())
        return orig(**kw)

    m.interdependency_modeling = rec
    _run(m, "stomax", steps=10, seed=3)
    a = seen[1]
    seen.clear()
    _run(m, "default", steps=10, seed=3)
    assert torch.allclose(a, seen[1], atol=1e-6)
    seen.clear()
    with pytest.warns(StomaxWarning, match="for one step"):
        _run(m, "stomax", steps=10, seed=3, options={"first_step": "family"})
    assert float(seen[1].abs().max()) == 0.0


@pytest.mark.parametrize("name,kw", [("default", {}), ("markov", {}), ("stomax", {}), ("ddim", {}),
                                     ("interp", {"p_prime": 0.5}), ("stomax", {"var": "unigem"})])
def test_every_sampler_finite_zero_com(name, kw):
    m = _FakeBFN()
    traj, seg = _run(m, name, steps=30, **kw)
    x = traj[-2][0]
    assert torch.isfinite(x).all()
    com = m.zero_center_of_mass(x, seg) - x
    assert float(com.abs().max()) < 1e-5


def test_exact_gaussian_variance_markov_sde():
    """Exact-score oracle (x0 ~ N(0, 1)): the final sample's variance is close to 1."""
    m = _FakeBFN()
    m.sample_steps = 200
    seg = torch.arange(400).repeat_interleave(2)  # 400 two-atom molecules
    torch.manual_seed(0)
    with stomax.use(m, "default"):
        x = m(800, None, segment_ids=seg)[-2][0]
    # per molecule zero CoM: the relative coordinate has variance 2 * 1 / 2 per atom
    assert float(x.var()) == pytest.approx(0.5, rel=0.15)


def test_per_molecule_rng_is_batch_independent():
    m = _FakeBFN()
    s = stomax.sampler("stomax")
    seg_a = torch.tensor([0] * 4 + [1] * 6)
    with stomax.use(m, s, rng="per_molecule", seed=7) as act:
        act.molecules_seen = 5
        a = m(10, None, sample_steps=10, segment_ids=seg_a)[-1][0]
    seg_b = torch.tensor([0] * 6)
    with stomax.use(m, s, rng="per_molecule", seed=7) as act:
        act.molecules_seen = 6
        b = m(6, None, sample_steps=10, segment_ids=seg_b)[-1][0]
    assert torch.allclose(a[4:], b, atol=1e-6)


def test_options_and_refusals():
    m = _FakeBFN()
    traj, _ = _run(m, "default", options={"grid": [0.0, 0.1, 0.5, 1.0]})
    assert len(traj) == 4
    with pytest.raises(SamplerValueError):
        _run(m, "default", options={"grid": [0.0, 0.6, 0.5, 1.0]})
    with pytest.raises(SamplerValueError):
        _run(m, "default", options={"first_step": "sometimes"})
    with pytest.raises(SamplerValueError, match="unigem_accurate"):
        _run(m, "stomax", var="unigem_accurate")


def test_clamp_sender_reproduces_clamped_bayesian_update():
    """The sender-clamp path equals (rho_t x_t + alpha clamp(y)) / rho_s with y = x0 + z/sqrt(alpha)."""
    torch.manual_seed(0)
    seg = torch.zeros(6, dtype=torch.long)
    proj = lambda x: x - x.mean(0, keepdim=True)  # noqa: E731
    t, u, s1 = 0.0, 0.001, 0.001
    x_t = torch.zeros(6, 3, dtype=torch.float64)
    x0 = proj(torch.randn(6, 3, dtype=torch.float64))
    z = torch.randn(6, 3, dtype=torch.float64)
    c = (*bfn.bfn_schedule(t, s1), *bfn.bfn_schedule(u, s1))
    native = stomax.sampler("default")
    noise = bfn.clamp_sender(proj)(z, x0, Coefficients(*c), native)
    out = native.step(x_t, torch.zeros_like(x0), *c, noise, x0_hat=x0, t=t, s=u)
    rho_t, rho_s = s1 ** (-2 * t), s1 ** (-2 * u)
    alpha = rho_s - rho_t
    y = proj(torch.clamp(x0 + z / math.sqrt(alpha), -10, 10))
    assert float((y.abs() >= 10).sum()) + float((x0 + z / math.sqrt(alpha)).abs().gt(10).sum()) > 0
    ref = (rho_t * x_t + alpha * y) / rho_s
    assert torch.allclose(out, ref, atol=1e-12)
    del seg


# ----------------------------------------------------------------------- CPU workarounds

def test_torch_scatter_standin_matches_reference():
    x = torch.randn(7, 3)
    idx = torch.tensor([0, 0, 1, 2, 2, 2, 1])
    with compat.stand_ins(["torch_scatter"]) as names:
        import torch_scatter
        mean = torch_scatter.scatter_mean(x, idx, dim=0)
        total = torch_scatter.scatter_add(x, idx, dim=0)
        peak, _ = torch_scatter.scatter_max(x, idx, dim=0)
    for k in range(3):
        assert torch.allclose(mean[k], x[idx == k].mean(0), atol=1e-6)
    assert torch.allclose(total[2], x[idx == 2].sum(0), atol=1e-6)
    assert torch.allclose(peak[1], x[idx == 1].max(0).values)
    if names:  # a stand-in lives for its block only
        assert "torch_scatter" not in sys.modules


def test_cuda_linspace_on_cpu():
    original = torch.linspace
    with compat.cuda_on_cpu(), compat.cuda_on_cpu():  # nested blocks: one shim
        if not torch.cuda.is_available():
            assert torch.linspace(-2, 2, 16, device="cuda:0").device.type == "cpu"
    assert torch.linspace is original
    assert compat.cuda_to_cpu("cuda") == ("cuda" if torch.cuda.is_available() else "cpu")


def test_trusted_torch_load_and_matplotlib_compat_are_scoped(tmp_path):
    original = torch.load
    torch.save({"a": 1}, tmp_path / "x.pt")
    with compat.trusted_torch_load():
        assert torch.load(tmp_path / "x.pt") == {"a": 1}
    assert torch.load is original
    from mpl_toolkits.mplot3d import Axes3D
    had = hasattr(Axes3D, "w_xaxis")
    with compat.matplotlib_compat():
        assert hasattr(Axes3D, "w_xaxis")
    assert hasattr(Axes3D, "w_xaxis") == had


def test_adapter_metadata_and_registry():
    a = geobfn.ADAPTER
    assert a.name == "geobfn" and a.module_file == "core/model/bfn/bfn_base.py"
    assert a.patch_class == "bfn4MolEGNN" and "first_step" in a.options
    from stomax.plugins import adapters
    assert "geobfn" in adapters()


def test_verify_checkout_rejects_non_checkout(tmp_path):
    from stomax.errors import PatchError
    with pytest.raises(PatchError):
        geobfn.ADAPTER.verify_checkout(tmp_path)
    warnings.simplefilter("default")


def test_import_failure_is_one_clear_error(tmp_path, monkeypatch):
    """A checkout whose bfn_base cannot be imported gives an AdapterError naming what to
    install, not a deep traceback."""
    from stomax.errors import AdapterError

    root = tmp_path / "GeoBFN"
    (root / "core" / "model" / "bfn").mkdir(parents=True)
    (root / "configs").mkdir()
    (root / "geobfn_train.py").write_text("")
    (root / "configs" / "bfn4molgen.yaml").write_text("")
    src = "import torch_cluster_that_does_not_exist\n" + "\n".join(geobfn.ADAPTER.patch_markers) + "\n"
    (root / "core" / "model" / "bfn" / "bfn_base.py").write_text(src)
    before = set(sys.modules)  # stand-ins this test installs are removed afterwards
    saved = {k: v for k, v in sys.modules.items() if k.split(".", 1)[0] == "core"}
    for k in saved:
        del sys.modules[k]
    monkeypatch.setattr(sys, "path", list(sys.path))
    try:
        with pytest.raises(AdapterError, match="cannot import GeoBFN.*pip install"):
            geobfn.import_bfn_base(root)
    finally:
        for k in [k for k in sys.modules if k.split(".", 1)[0] == "core"]:
            del sys.modules[k]
        sys.modules.update(saved)
        for k in set(sys.modules) - before:  # drop stand-ins this test installed
            if getattr(sys.modules[k], "__stomax_standin__", False) or getattr(sys.modules[k], "__stomax_stub__", False):
                del sys.modules[k]


def test_predict_eps_and_schedule_hooks():
    from stomax.plugins import get_plugin_manager

    hook = get_plugin_manager().hook
    m = _FakeBFN()
    mu, sigma = hook.schedule(model=m, t=0.4)  # per channel of [coordinates | charge]
    assert mu.shape == (1, 4) and mu[0, 0].item() == pytest.approx(bfn.bfn_schedule(0.4, 0.001)[0])
    assert sigma[0, 3].item() == pytest.approx(bfn.bfn_schedule(0.4, 0.15)[1])
    torch.manual_seed(0)
    seg = torch.tensor([0] * 4 + [1] * 6)
    x_t = torch.cat([m.zero_center_of_mass(torch.randn(10, 3), seg) * 0.3, torch.randn(10, 1) * 0.1], 1)
    pred = hook.predict_eps(model=m, x_t=x_t, t=0.4, context={"edge_index": None, "segment_ids": seg})
    assert pred.eps is None and pred.x0.shape == (10, 4)
    eps = eps_from_x0(x_t, pred.x0, mu, sigma)
    assert torch.allclose(mu.float() * pred.x0 + sigma.float() * eps, x_t, atol=1e-5)
    assert hook.schedule(model=object(), t=0.4) is None
