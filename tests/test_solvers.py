"""The few-step solvers against an analytic model: Gaussian-mixture data with the exact noise
predictor, through :mod:`stomax.loop` (the path every adapter's chain takes).

* deterministic second-order solvers cut the endpoint error >= 3x when the step halves (DDIM ~2x);
* the first-order reductions: ``dpmpp_2m``'s first step is ``ddim``, ``dpmpp_2m_sde``'s is
  ``default``, ``sa_solver(order=1)`` is ``ddim`` at ``tau=0`` and ``default`` at ``tau=1``, to 1e-6;
  its large-``tau`` limit is StoMax's mean with the posterior variance;
* the stochastic solvers' samples are closer to the data (sliced W1) than ``default``'s at equal NFE;
* NFE counts are exact, and budgets give the right step counts.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import stomax
from stomax import loop, plugins
from stomax.adapter import Adapter
from stomax.grid import spaced_lattice_grid, spaced_times
from stomax.samplers import Sampler
from stomax.solvers import nfe_of, steps_for_nfe


class GMM:
    """x0 ~ 0.4 N((-2, 0, 0), 0.3 I) + 0.6 N((1.5, 1, 0), 0.5 I); alpha_t = cos(pi/2 (0.002 + 0.996 t))."""

    m = torch.tensor([[-2.0, 0.0, 0.0], [1.5, 1.0, 0.0]], dtype=torch.float64)
    s2 = torch.tensor([0.3, 0.5], dtype=torch.float64)
    w = torch.tensor([0.4, 0.6], dtype=torch.float64)

    @staticmethod
    def schedule(t):
        a = math.cos(math.pi / 2 * (0.002 + 0.996 * float(t)))
        return a, math.sqrt(1 - a * a)

    def eps(self, x, t):
        mu, sg = self.schedule(t)
        var = mu * mu * self.s2 + sg * sg
        d = x.unsqueeze(-2) - mu * self.m
        logp = torch.log(self.w) - 0.5 * (d * d).sum(-1) / var - 1.5 * torch.log(var)
        r = torch.softmax(logp, -1).unsqueeze(-1)
        x0 = (r * (self.m + (mu * self.s2 / var).unsqueeze(-1) * d)).sum(-2)
        return (x - mu * x0) / sg

    def data(self, n, seed=5):
        gen = torch.Generator().manual_seed(seed)
        k = torch.multinomial(self.w, n, replacement=True, generator=gen)
        return self.m[k] + torch.randn(n, 3, generator=gen, dtype=torch.float64) * self.s2[k].sqrt().unsqueeze(-1)


class GMMAdapter(Adapter):
    name = "gmm-solver-test"

    def claims(self, target):
        return isinstance(target, GMM)

    def predict_eps(self, model, x_t, t, context):
        return model.eps(x_t, t)

    def schedule(self, model, t):
        return model.schedule(t)


@pytest.fixture(scope="module")
def gmm():
    adapter = GMMAdapter()
    plugins.register(adapter, name=adapter.name)
    yield GMM()
    plugins.unregister(adapter)


def lam(t):
    mu, sg = GMM.schedule(t)
    return math.log(mu / sg)


def grid(n, spacing="uniform"):
    return spaced_times(n, spacing, lam, 1.0, 0.0)


def run(model, sampler, x, g, seed=0):
    torch.manual_seed(seed)
    chain = loop.Chain(model, sampler, noise=lambda like: torch.randn(like.shape, dtype=like.dtype))
    state = loop.ChainState()
    out = loop.sample(chain, x.clone(), g, state=state)
    return out, state


def smp(name, **kw):
    return stomax.sampler(name, **kw)


@pytest.fixture(scope="module")
def x_T():
    return torch.randn(1, 300, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64)


def test_second_order_solvers_converge_at_second_order(gmm, x_T):
    ref, _ = run(gmm, smp("dpmpp_2m"), x_T, grid(2000))
    ratios = {}
    for name, kw in [("ddim", {}), ("dpmpp_2m", {}), ("heun", {}), ("sa_solver", {"tau": 0.0}),
                     ("sa_solver", {"tau": 0.0, "order": 3})]:
        e40 = (run(gmm, smp(name, **kw), x_T, grid(40))[0] - ref).abs().max().item()
        e80 = (run(gmm, smp(name, **kw), x_T, grid(80))[0] - ref).abs().max().item()
        ratios[smp(name, **kw).label()] = e40 / e80
    assert 1.5 < ratios["ddim"] < 2.5, ratios
    for label, r in ratios.items():
        if label != "ddim":
            assert r >= 3.0, f"{label}: endpoint error fell only {r:.2f}x when the step halved ({ratios})"


@pytest.mark.parametrize("solver,member", [
    (("dpmpp_2m", {}), ("ddim", {})),
    (("dpmpp_2m_sde", {}), ("default", {})),
    (("dpmpp_2m_sde", {"eta": 0.0}), ("ddim", {})),
    (("sa_solver", {"tau": 0.0}), ("ddim", {})),
    (("sa_solver", {"tau": 1.0}), ("default", {})),
])
def test_the_first_step_is_the_family_member(gmm, x_T, solver, member):
    """One step (no history yet): the solver's step is its first-order family member."""
    g = [1.0, 0.7]
    a, _ = run(gmm, smp(solver[0], **solver[1]), x_T, g, seed=3)
    b, _ = run(gmm, smp(member[0], **member[1]), x_T, g, seed=3)
    assert (a - b).abs().max().item() < 1e-6


@pytest.mark.parametrize("tau,member", [(0.0, "ddim"), (1.0, "default")])
def test_sa_solver_order_1_is_the_family_member_on_a_whole_chain(gmm, x_T, tau, member):
    a, _ = run(gmm, smp("sa_solver", order=1, tau=tau), x_T, grid(12), seed=4)
    b, _ = run(gmm, smp(member), x_T, grid(12), seed=4)
    assert (a - b).abs().max().item() < 1e-6


def test_sa_solver_large_tau_is_stomax_mean_with_the_posterior_variance():
    sa = smp("sa_solver", order=1, tau=30.0)
    stomax_post = smp("stomax", var="posterior", allow_biased=True)
    stomax_sde = smp("stomax")
    c = (0.5, 0.8, 0.7, 0.6)  # mu_t, sigma_t, mu_s, sigma_s: lambda rises
    g, v = (float(x) for x in sa.coefficients(*c))
    gp, vp = (float(x) for x in stomax_post.coefficients(*c))
    _, vs = (float(x) for x in stomax_sde.coefficients(*c))
    assert abs(g - gp) < 1e-6 and abs(v - vp) < 1e-6   # gamma -> 0, var -> sigma_s^2
    assert abs(v - vs) > 0.1                            # not StoMax's 2 sigma_t sigma_s


def _w1(a, b):
    dirs = torch.nn.functional.normalize(torch.randn(16, 3, generator=torch.Generator().manual_seed(0),
                                                     dtype=torch.float64), dim=-1)
    return sum((torch.sort(a @ d).values - torch.sort(b @ d).values).abs().mean().item() for d in dirs) / 16


def test_stochastic_solvers_reach_the_data_faster_than_default(gmm):
    data = gmm.data(4000)
    x = torch.randn(1, 4000, 3, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    g = grid(20, "logsnr")
    w = {name: _w1(run(gmm, smp(name), x, g, seed=7)[0][0], data) for name in ("default", "dpmpp_2m_sde", "sa_solver")}
    assert w["dpmpp_2m_sde"] < w["default"] and w["sa_solver"] < w["default"], w


@pytest.mark.parametrize("name,calls", [("default", lambda n: n), ("dpmpp_2m", lambda n: n),
                                        ("sa_solver", lambda n: n), ("heun", lambda n: 2 * n - 1)])
def test_nfe_is_counted_exactly(gmm, x_T, name, calls):
    for n in (1, 5, 9):
        _, state = run(gmm, smp(name), x_T, grid(n))
        assert state.nfe == calls(n) == nfe_of(smp(name), n, 0)


def test_budgets():
    assert steps_for_nfe(smp("default"), 20) == 19        # + 1 final decode
    assert steps_for_nfe(smp("dpmpp_2m"), 10, final_calls=0) == 10
    assert steps_for_nfe(smp("heun"), 20) == 10           # 2 * 10 - 1 + 1
    assert nfe_of(smp("heun"), steps_for_nfe(smp("heun"), 21), 1) <= 21
    with pytest.raises(stomax.errors.SamplerValueError, match="budget"):
        steps_for_nfe(smp("heun"), 1)


@pytest.mark.parametrize("spec", [("dpmpp_2m", {}), ("dpmpp_2m_sde", {"eta": 0.5}), ("sa_solver", {"order": 3, "tau": 0.7}),
                                  ("heun", {}), ("sa_solver", {"temperature": 0.9})])
def test_solver_configs_round_trip(spec):
    s = smp(spec[0], **spec[1])
    assert Sampler.from_config(s.config()) == s
    assert s.label().startswith(spec[0])


@pytest.mark.parametrize("bad", [{"order": 4}, {"tau": -1}, {"tau": "x"}])
def test_solver_parameters_are_checked(bad):
    with pytest.raises(stomax.errors.SamplerValueError):
        smp("sa_solver", **bad)


def test_spacings_on_the_lattice():
    from stomax.embedded.schedule import Schedule

    s = Schedule(1000)
    lam_k = np.log(s.mu) - np.log(s.sigma)
    for spacing in ("uniform", "logsnr", "karras"):
        for n in (5, 10, 50, 200):
            g = spaced_lattice_grid(1000, n, spacing, lam_k)
            assert g[0] == 1000 and g[-1] == 0 and len(g) == n + 1
            assert all(a > b for a, b in zip(g, g[1:])), (spacing, n, g)
    g = spaced_lattice_grid(1000, 10, "logsnr", lam_k)
    steps = np.diff(lam_k[g])
    assert steps.max() / steps.min() < 3  # near-uniform in lambda (lattice snapping aside)


def test_spacing_is_checked():
    with pytest.raises(stomax.errors.SamplerValueError, match="spacing"):
        spaced_lattice_grid(100, 10, "cosine", None)


# --------------------------------------------------------------- on the real upstreams

def _loaded(flavour, tmp_path, **overrides):
    from conftest import upstream_repo
    from stomax import demo
    from stomax.plugins import get_adapter

    repo = upstream_repo("unigem" if flavour == "unigem_bfn" else flavour)
    adapter = get_adapter("unigem" if flavour == "unigem_bfn" else flavour)
    if flavour == "geobfn":
        exp = demo.write_geobfn_demo(repo, tmp_path / "g", hidden_nf=16)["out"]
        return adapter, adapter.load_model(exp, checkout=repo)
    name = "unigem" if flavour == "unigem_bfn" else flavour
    extra = dict(bfn_schedule=1, atom_type_pred=1, property_pred=1) if flavour == "unigem_bfn" else {}
    args = demo.tiny_args(name, timesteps=40, nf=16, **extra, **overrides)
    d = demo.save_model_dir(demo.build_model(repo, args, flavour=name)[0], args, tmp_path / name)
    return adapter, adapter.load_model(d, checkout=repo)


@pytest.mark.integration
@pytest.mark.parametrize("flavour", ["edm", "unigem", "unigem_bfn", "geobfn"])
def test_solvers_on_every_upstream(flavour, tmp_path, one_torch_thread):
    """Through each adapter's sample_molecules (the patched per-step method for EDM / UniGEM,
    stomax's loop for the BFNs): every solver samples finite molecules with the NFE it reports;
    sa_solver(order=1, tau=0) is ddim there too, and logsnr spacing runs."""
    import numpy as np

    adapter, model = _loaded(flavour, tmp_path)
    n = 8
    outs = {}
    for name, kw in [("ddim", {}), ("sa_solver", {"order": 1, "tau": 0.0}), ("dpmpp_2m", {}),
                     ("dpmpp_2m_sde", {}), ("sa_solver", {}), ("heun", {})]:
        s = smp(name, **kw)
        out = adapter.sample_molecules(model, 3, s, n_steps=n, seed=0, batch_size=3, spacing="uniform")
        assert np.isfinite(out["positions"]).all(), s.label()
        expect = nfe_of(s, n, adapter.final_calls)
        if flavour in ("geobfn", "unigem_bfn") and name == "heun":
            expect -= 1  # the first step out of the BFN prior is the native first-order one
        assert out["nfe"] == expect, (s.label(), out["nfe"])
        outs[s.label()] = out["positions"]
    assert np.abs(outs["ddim"] - outs["sa_solver(order=1,tau=0.0)"]).max() < 1e-4
    assert np.abs(outs["ddim"] - outs["dpmpp_2m"]).max() > 0  # second order from step 2 on
    spaced = adapter.sample_molecules(model, 3, smp("dpmpp_2m"), n_steps=n, seed=0, batch_size=3, spacing="logsnr")
    assert np.isfinite(spaced["positions"]).all() and spaced["nfe"] == n + adapter.final_calls
    assert np.abs(spaced["positions"] - outs["dpmpp_2m"]).max() > 0
    # a solver's own spacing (auto) is logsnr; the family's is the model's uniform grid
    auto = adapter.sample_molecules(model, 3, smp("dpmpp_2m"), n_steps=n, seed=0, batch_size=3)
    assert np.array_equal(auto["positions"], spaced["positions"])
    auto = adapter.sample_molecules(model, 3, smp("ddim"), n_steps=n, seed=0, batch_size=3)
    assert np.array_equal(auto["positions"], outs["ddim"])


@pytest.mark.integration
def test_solver_through_the_patched_edm_sample_equals_the_loop(tmp_path, one_torch_thread):
    """dpmpp_2m in EDM's own sample() (patched per-step method, history kept per upstream call)
    equals dpmpp_2m in stomax's loop over EDM's hooks (same start, same grid)."""
    from stomax.noise import GlobalNoise

    adapter, loaded = _loaded("edm", tmp_path)
    m = loaded.module
    B, N = 2, 5
    node_mask = torch.ones(B, N, 1)
    edge_mask = (torch.ones(B, N, N) - torch.eye(N)).reshape(-1, 1)
    torch.manual_seed(3)
    z = m.sample_combined_position_feature_noise(B, N, node_mask)
    torch.manual_seed(0)
    grid = [p / m.T for p in range(m.T, -1, -4)]
    chain = loop.Chain(m, smp("dpmpp_2m"), noise=lambda like: GlobalNoise()(like, node_mask, 3),
                       context={"node_mask": node_mask, "edge_mask": edge_mask, "context": None},
                       project=loop.masked_projection(node_mask, 3))
    with torch.no_grad():
        via_loop = loop.sample(chain, z.clone(), grid)
    def upstream_loop():  # EDM's own iteration over t, calling the (patched) per-step method
        zs = z.clone()
        for s in reversed(range(0, m.T)):
            s_a = torch.full((B, 1), s) / m.T
            zs = m.sample_p_zs_given_zt(s_a, s_a + 1 / m.T, zs, node_mask, edge_mask, None)
        return zs

    torch.manual_seed(0)
    with torch.no_grad(), stomax.use(m, "dpmpp_2m", options={"n_steps": m.T // 4, "spacing": "uniform"}):
        zs = upstream_loop()
    # outside upstream's sample() the steps are separate single steps (first order): not equal
    assert (zs - via_loop).abs().max() > 1e-5
    # inside it (one chain), the history makes them equal
    from stomax_adapters.edm import ADAPTER

    torch.manual_seed(0)
    with torch.no_grad(), stomax.use(m, "dpmpp_2m", options={"n_steps": m.T // 4, "spacing": "uniform"}) as ap:
        with ADAPTER._running(m, ap):  # what the patched sample() wraps around upstream's loop
            zs = upstream_loop()
    assert (zs - via_loop).abs().max() < 1e-5
