"""Closed-form checks of every mean and variance rule, and their invariants."""
import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import stomax
from stomax import family
from stomax.errors import NonFiniteError, SamplerValueError

# one VP step (t -> s) with mu^2 + sigma^2 = 1
MU_T, MU_S = 0.6, 0.8
SIG_T, SIG_S = math.sqrt(1 - MU_T**2), math.sqrt(1 - MU_S**2)
G_MARKOV = MU_T * SIG_S**2 / (MU_S * SIG_T)


def coeffs(name, **kw):
    g, v = stomax.sampler(name, **kw).coefficients(MU_T, SIG_T, MU_S, SIG_S)
    return g.item(), v.item()


def test_markov_gamma_closed_form():
    assert coeffs("markov")[0] == pytest.approx(G_MARKOV, rel=1e-12)


@pytest.mark.parametrize("name,gamma", [("ddim", SIG_S), ("stomax", 0.0)])
def test_ddim_and_stomax_gamma(name, gamma):
    assert coeffs(name)[0] == pytest.approx(gamma, abs=1e-15)


@pytest.mark.parametrize("name", ["markov", "ddim", "stomax"])
def test_sde_variance(name):
    g, v = coeffs(name)
    assert v == pytest.approx(2 * SIG_T * (SIG_S - g), rel=1e-12, abs=1e-15)


def test_posterior_variance_and_ddim_is_deterministic():
    g, v = coeffs("markov", var="posterior")
    assert v == pytest.approx(SIG_S**2 - G_MARKOV**2, rel=1e-12)
    assert coeffs("ddim")[1] == 0.0 and coeffs("ddim", var="posterior")[1] == 0.0


def test_unigem_variance_and_temperature():
    assert coeffs("stomax", var="unigem")[1] == pytest.approx(2 * SIG_T * SIG_S, rel=1e-12)
    assert coeffs("stomax", temperature=0.5)[1] == pytest.approx(0.5 * 2 * SIG_T * SIG_S, rel=1e-12)


@pytest.mark.parametrize("p", [0.0, 0.3, 1.0])
def test_interpolations(p):
    assert coeffs("interp", p_prime=p)[0] == pytest.approx(p * G_MARKOV, abs=1e-15)
    assert coeffs("interp", p_double_prime=p)[0] == pytest.approx(p * G_MARKOV + (1 - p) * SIG_S, abs=1e-15)


def test_interpolation_endpoints_are_the_named_samplers():
    assert coeffs("interp", p_prime=0.0) == pytest.approx(coeffs("stomax"))
    assert coeffs("interp", p_prime=1.0) == pytest.approx(coeffs("markov"))
    assert coeffs("interp", p_double_prime=1.0) == pytest.approx(coeffs("markov"))
    assert coeffs("interp", p_double_prime=0.0) == pytest.approx(coeffs("ddim"), abs=1e-15)


def test_step_equals_paper_form():
    """x0-form == the paper's x_s = (mu_s/mu_t) x_t - ((mu_s/mu_t) sigma_t - gamma) eps + sqrt(var) z."""
    torch.manual_seed(0)
    x, e, z = (torch.randn(4, 7, 3, dtype=torch.float64) for _ in range(3))
    for name, kw in [("markov", {}), ("ddim", {}), ("stomax", {}), ("interp", {"p_prime": 0.4})]:
        s = stomax.sampler(name, **kw)
        g, v = s.coefficients(MU_T, SIG_T, MU_S, SIG_S)
        paper = (MU_S / MU_T) * x - ((MU_S / MU_T) * SIG_T - g) * e + v.sqrt() * z
        torch.testing.assert_close(s.step(x, e, MU_T, SIG_T, MU_S, SIG_S, z), paper, rtol=1e-12, atol=1e-12)


def edm_native_step(z_t, eps, alpha_t, sigma_t, alpha_s, sigma_s, noise):
    """EDM's p(z_s | z_t), written from Hoogeboom et al. 2022 (Sec. 3 / App. B)."""
    alpha_ts = alpha_t / alpha_s
    sigma2_ts = sigma_t**2 - alpha_ts**2 * sigma_s**2
    mean = z_t / alpha_ts - sigma2_ts / (alpha_ts * sigma_t) * eps
    std = math.sqrt(sigma2_ts) * sigma_s / sigma_t
    return mean + std * noise


def test_default_is_edm_native_posterior_step():
    torch.manual_seed(1)
    x, e, z = (torch.randn(3, 9, 8, dtype=torch.float64) for _ in range(3))
    for (mt, ms) in [(0.6, 0.8), (0.05, 0.0501), (0.999, 0.9995)]:
        st, ss = math.sqrt(1 - mt**2), math.sqrt(1 - ms**2)
        ours = stomax.sampler("default").step(x, e, mt, st, ms, ss, z)
        torch.testing.assert_close(ours, edm_native_step(x, e, mt, st, ms, ss, z), rtol=1e-10, atol=1e-10)


def test_x0_form_finite_at_bfn_prior():
    """mu_t = sigma_t = 0 (BFN start): Markov gamma is 0 and x0_hat comes from the model."""
    s = stomax.sampler("markov", var="posterior")
    g, v = s.coefficients(0.0, 0.0, 0.3, math.sqrt(0.3 * 0.7))
    assert g.item() == 0.0 and v.item() == pytest.approx(0.21)
    x0 = torch.ones(2, 3)
    out = s.step(torch.zeros(2, 3), torch.zeros(2, 3), 0.0, 0.0, 0.3, math.sqrt(0.21), None, x0_hat=x0)
    assert torch.isfinite(out).all() and torch.allclose(out, 0.3 * x0)


@pytest.mark.parametrize("bad", [{"p_prime": 1.5}, {"p_prime": -0.1}, {"p_double_prime": 2},
                                 {"p_prime": "x"}])
def test_interp_out_of_range(bad):
    with pytest.raises(SamplerValueError, match=list(bad)[0]):
        stomax.sampler("interp", **bad)


def test_interp_needs_exactly_one():
    with pytest.raises(SamplerValueError, match="exactly one"):
        stomax.sampler("interp")
    with pytest.raises(SamplerValueError, match="exactly one"):
        stomax.sampler("interp", p_prime=0.5, p_double_prime=0.5)


@pytest.mark.parametrize("t", [-1.0, float("nan"), float("inf"), "hot"])
def test_bad_temperature(t):
    with pytest.raises(SamplerValueError, match="temperature"):
        stomax.sampler("stomax", temperature=t)


def test_unknown_sampler_lists_known():
    with pytest.raises(stomax.UnknownSamplerError) as info:
        stomax.sampler("stomx")
    msg = str(info.value)
    assert "stomx" in msg and all(n in msg for n in ("ddim", "default", "interp", "markov", "stomax"))


def test_unknown_parameter_names_valid_ones():
    with pytest.raises(SamplerValueError, match="p_prime"):
        stomax.sampler("stomax", p_prime=0.5)


def test_unknown_variance_rule():
    with pytest.raises(SamplerValueError, match="var="):
        stomax.sampler("markov", var="langevin")


def test_stomax_posterior_needs_explicit_request():
    with pytest.raises(SamplerValueError, match="half"):
        stomax.sampler("stomax", var="posterior")
    with pytest.warns(stomax.StomaxWarning, match="half"):
        stomax.sampler("stomax", var="posterior", allow_biased=True)
    with pytest.raises(SamplerValueError, match="half"):
        stomax.sampler("interp", p_prime=0.0, var="posterior")


def test_reversed_grid_rejected():
    """Stepping towards *more* noise makes gamma_markov > sigma_s: a clear error, no NaN."""
    with pytest.raises(SamplerValueError, match="signal-to-noise"):
        stomax.sampler("markov").coefficients(MU_S, SIG_S, MU_T, SIG_T)


def test_nan_eps_rejected():
    e = torch.zeros(2, 4, 3)
    e[1, 2, 0] = float("nan")
    with pytest.raises(NonFiniteError, match="nan"):
        stomax.sampler("stomax").step(torch.zeros(2, 4, 3), e, MU_T, SIG_T, MU_S, SIG_S, torch.zeros(2, 4, 3))


def test_tensor_coefficients_broadcast():
    B = 5
    mt = torch.full((B, 1, 1), MU_T)
    out = stomax.sampler("markov").step(torch.ones(B, 4, 3), torch.ones(B, 4, 3), mt, mt.new_full((B, 1, 1), SIG_T),
                                        MU_S, SIG_S, torch.zeros(B, 4, 3))
    ref = stomax.sampler("markov").step(torch.ones(B, 4, 3), torch.ones(B, 4, 3), MU_T, SIG_T, MU_S, SIG_S,
                                        torch.zeros(B, 4, 3))
    torch.testing.assert_close(out, ref)


# ------------------------------------------------------------------ property tests

def vp_pair():
    """(mu_t, sigma_t, mu_s, sigma_s) of a VP step with SNR strictly increasing."""
    return st.tuples(st.floats(1e-4, 0.9999), st.floats(1e-3, 0.999)).map(
        lambda p: (p[0], math.sqrt(1 - p[0] ** 2), *(lambda m: (m, math.sqrt(1 - m**2)))(p[0] + (1 - p[0]) * p[1])))


def bfn_pair():
    """BFN: mu = 1 - s1^(2t), sigma = sqrt(mu (1 - mu)), t increasing = less noise."""
    def make(p):
        s1, t, dt = p
        m = lambda u: 1 - s1 ** (2 * u)
        t2 = min(1.0, t + dt)
        mt, ms = m(t), m(t2)
        return mt, math.sqrt(mt * (1 - mt)), ms, math.sqrt(ms * (1 - ms))
    return st.tuples(st.floats(1e-3, 0.5), st.floats(0.0, 0.95), st.floats(1e-3, 0.05)).map(make)


SAMPLERS = [("markov", {}), ("ddim", {}), ("stomax", {}), ("default", {}), ("markov", {"var": "posterior"}),
            ("interp", {"p_prime": 0.37}), ("interp", {"p_double_prime": 0.61}), ("stomax", {"var": "unigem"})]


@settings(max_examples=200, deadline=None)
@given(st.one_of(vp_pair(), bfn_pair()), st.sampled_from(SAMPLERS))
def test_gamma_in_range_and_variance_nonnegative(pair, choice):
    mu_t, sigma_t, mu_s, sigma_s = pair
    if not (mu_s / sigma_s > (mu_t / sigma_t if sigma_t else 0) if sigma_s else True):
        return  # not an SNR-increasing step (hypothesis may hit float ties)
    g, v = stomax.sampler(choice[0], **choice[1]).coefficients(mu_t, sigma_t, mu_s, sigma_s)
    assert 0.0 <= g.item() <= sigma_s * (1 + 1e-12)
    assert v.item() >= 0.0 and math.isfinite(v.item())
