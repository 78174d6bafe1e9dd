"""Exact-score Gaussian oracle on EDM's polynomial_2 schedule (T = 1000, strided grids).

Data x0 ~ N(m, v0 I) has the closed-form eps_hat(x_t) = sigma_t (x_t - mu_t m) / (mu_t^2 v0 + sigma_t^2).
Every family step is then linear-Gaussian, so the final variance is propagated *exactly* through
the sampler's own ``step`` and ``coefficients`` (no Monte-Carlo noise), and a Monte-Carlo run
checks the noise path, means and covariances.
"""
import pytest
import torch

import stomax
from stomax.embedded.schedule import polynomial_alphas2
from stomax.grid import lattice_grid

A2 = torch.tensor(polynomial_alphas2(1000, 1e-5, 2.0), dtype=torch.float64)
MU, SIG = A2.sqrt(), (1 - A2).sqrt()
V0 = 0.25  # target variance


def exact_final_variance(sampler, n_steps, v0=V0):
    var_x = torch.tensor(1.0, dtype=torch.float64)  # x_T ~ N(0, 1)
    grid = lattice_grid(1000, n_steps)
    one = torch.ones(1, dtype=torch.float64)
    for t, s in zip(grid[:-1], grid[1:]):
        mt, st, ms, ss = MU[t], SIG[t], MU[s], SIG[s]
        k = st / (mt**2 * v0 + st**2)  # eps_hat = k x_t
        a = sampler.step(one, k * one, mt, st, ms, ss, None)  # the linear map x_t -> mean of x_s
        _, var = sampler.coefficients(mt, st, ms, ss)
        var_x = a[0] ** 2 * var_x + var
    return (var_x / MU[0] ** 2).item()  # the t = 0 decode divides by mu_0


# the numbers of SPEC section 1, measured inside EDM's own loop
ORACLE = {
    ("default", ()): (0.156, 0.222, 0.248),
    ("markov", ()): (0.250, 0.250, 0.250),
    ("ddim", ()): (0.188, 0.237, 0.250),
    ("stomax", ()): (0.291, 0.270, 0.254),
    ("stomax", (("var", "posterior"), ("allow_biased", True))): (0.097, 0.115, 0.124),
}


@pytest.mark.filterwarnings("ignore::stomax.StomaxWarning")
@pytest.mark.parametrize("key", list(ORACLE), ids=lambda k: k[0] + ("+posterior" if k[1] else ""))
def test_oracle_variances(key):
    sampler = stomax.sampler(key[0], **dict(key[1]))
    got = [exact_final_variance(sampler, k) for k in (10, 50, 1000)]
    assert got == pytest.approx(ORACLE[key], abs=2.5e-3), got


def test_interpolations_are_monotone_in_stochasticity():
    """At 50 steps: DDIM < Markov+sde-ish ordering of the spread along p' and p''."""
    v_pp = [exact_final_variance(stomax.sampler("interp", p_prime=p), 50) for p in (0, 0.5, 1)]
    v_pdp = [exact_final_variance(stomax.sampler("interp", p_double_prime=p), 50) for p in (0, 0.5, 1)]
    assert v_pp[0] > v_pp[1] > v_pp[2] - 1e-9  # StoMax over-disperses most
    assert v_pdp[0] < v_pdp[1] < v_pdp[2] + 1e-9  # DDIM under-disperses at few steps


@pytest.mark.parametrize("name", ["default", "ddim"])
def test_monte_carlo_mean_and_covariance(name):
    """2-D Gaussian with mean m and covariance C through 200 steps: sample moments match."""
    g = torch.Generator().manual_seed(0)
    m = torch.tensor([1.0, -0.5], dtype=torch.float64)
    L = torch.tensor([[0.6, 0.0], [0.3, 0.4]], dtype=torch.float64)
    C = L @ L.T
    n = 20000
    sampler = stomax.sampler(name)
    x = torch.randn(n, 2, dtype=torch.float64, generator=g)
    grid = lattice_grid(1000, 200)
    eye = torch.eye(2, dtype=torch.float64)
    for t, s in zip(grid[:-1], grid[1:]):
        mt, st, ms, ss = MU[t], SIG[t], MU[s], SIG[s]
        P = torch.linalg.inv(mt**2 * C + st**2 * eye)  # eps_hat = sigma_t P (x - mu_t m)
        eps = st * (x - mt * m) @ P.T
        z = torch.randn(x.shape, dtype=torch.float64, generator=g)
        x = sampler.step(x, eps, mt, st, ms, ss, z)
    x0 = x / MU[0]
    torch.testing.assert_close(x0.mean(0), m, atol=0.02, rtol=0)
    cov = torch.cov(x0.T)
    tol = 0.03 if name == "default" else 0.04  # 200 DDIM steps are slightly under-dispersed
    torch.testing.assert_close(cov, C, atol=tol, rtol=0)


def test_stomax_sde_over_disperses_and_posterior_does_not():
    """The paper's temperature effect: StoMax+sde spreads more than the target at few steps,
    Markov+posterior (native) less, and a temperature < 1 pulls StoMax back."""
    assert exact_final_variance(stomax.sampler("stomax"), 10) > 1.1 * V0
    assert exact_final_variance(stomax.sampler("default"), 10) < V0
    assert exact_final_variance(stomax.sampler("stomax", temperature=0.7), 10) < \
        exact_final_variance(stomax.sampler("stomax"), 10)
