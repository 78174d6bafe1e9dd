"""Few-step solvers: DPM-Solver++(2M), its SDE form, SA-Solver and Heun (registered with the
built-in samplers, :mod:`stomax.builtin`).

Every solver is written in ``(mu_t, sigma_t)`` form from the ``schedule`` hook, with the log
signal-to-noise ratio ``lambda = log(mu / sigma)`` and ``h = lambda_s - lambda_t`` for a step
from ``t`` to the less noisy ``s``, so it applies to DDPM and BFN schedules alike; masks and the
zero centre of mass are the loop's, as for every sampler.  The coefficients are computed on the
host in float64 from the chain's host schedule (``history.host``), the update is a few tensor
operations: a step never reads the device.

Each solver has a first-order step that is a member of the family (:mod:`stomax.family`), used
on the first step (no history yet), where ``lambda`` is infinite (a BFN prior, ``sigma_t = 0``;
a last step to ``sigma_s = 0``), for a step called on its own, and by the grid validation:

=================  ===========================  =======================================
name               first-order step             higher order
=================  ===========================  =======================================
``dpmpp_2m``       ``ddim``                     DPM-Solver++(2M), data prediction (Lu et al. 2022)
``dpmpp_2m_sde``   ``default`` at ``eta = 1``   SDE-DPM-Solver++(2M), midpoint
``sa_solver``      ``tau = 0``: ``ddim``,       SA-Solver predictor (order 1-3) + corrector
                   ``tau = 1``: ``default``     (order >= 2), one network call per step
``heun``           ``ddim`` (Euler)             Heun on the probability-flow ODE (Karras et
                                                al. 2022), two calls per step, Euler last
=================  ===========================  =======================================

SA-Solver's stochastic step (Xue et al. 2023) in data prediction::

    x_s = (sigma_s/sigma_t) e^{-tau^2 h} x_t + sum_j b_j x0_j + sigma_s sqrt(1 - e^{-2 tau^2 h}) z
    b_j = sigma_s (1 + tau^2) int_{lambda_t}^{lambda_s} e^{-tau^2 (lambda_s - l)} e^{l} L_j(l) dl

with ``L_j`` the Lagrange basis over the last ``order`` x0 predictions' ``lambda`` (the integrals
by Gauss-Legendre quadrature, exact for these polynomial-times-exponential integrands to float64
round-off).  At order 1 it is the family's ``gamma = sigma_s e^{-tau^2 h}`` with the posterior
variance (:func:`stomax.family.gamma_tau`): ``tau = 0`` is DDIM, ``tau = 1`` DDPM / the native
rule; as ``tau -> inf`` the mean tends to StoMax's ``mu_s x0_hat`` (gamma -> 0) and the variance
to ``sigma_s^2``, the *posterior* rule at gamma = 0 -- ``stomax(var='posterior')``, which halves
the target variance -- not StoMax's ``sde`` variance ``2 sigma_t sigma_s``.  ``dpmpp_2m_sde``
with ``eta`` is the same first-order step at ``tau^2 = eta``.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from . import family
from .errors import SamplerValueError
from .noise import to_device
from .samplers import Sampler, SamplerSpec, StepOutput

__all__ = ["Solver", "steps_for_nfe", "nfe_of", "SPECS"]

_GL_X, _GL_W = np.polynomial.legendre.leggauss(24)


class Solver(Sampler):
    """A solver: its family first-order step (``gamma``, ``var``, as a :class:`Sampler`) plus
    ``order`` and the higher-order update :meth:`solve`."""

    calls_per_step = 1
    #: measured on the embedded model: logsnr beats uniform for every solver at 10-50 NFE
    default_spacing = "logsnr"

    def __init__(self, name: str, gamma_rule, *, mean: str, var: str, params: dict, order: int,
                 temperature: float = 1.0):
        super().__init__(name, gamma_rule, mean=mean, var=var, temperature=temperature, params=params)
        self.order = order

    def calls(self, n_steps: int) -> int:
        """Network calls of ``n_steps`` steps (the chain's final decode not included)."""
        return self.calls_per_step * int(n_steps)

    def first_order(self, state, eps_hat, coeffs, noise, history) -> StepOutput:
        return self.step_output(state.x_t, eps_hat, coeffs.mu_t, coeffs.sigma_t, coeffs.mu_s, coeffs.sigma_s,
                                noise, x0_hat=state.x0_hat, t=state.t, s=state.s,
                                validate=not (history is not None and history.validated))

    def solve(self, state, eps_hat, coeffs, noise, history, denoise) -> StepOutput:
        """One step; a solver that adds nothing takes its first-order step."""
        return self.first_order(state, eps_hat, coeffs, noise, history)


# ------------------------------------------------------------------- host-side helpers

def _arr(v) -> np.ndarray:
    return np.asarray(v.numpy() if isinstance(v, torch.Tensor) else v, dtype=np.float64)


def _lam(mu, sigma) -> np.ndarray:
    mu, sigma = _arr(mu), _arr(sigma)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.log(mu) - np.log(sigma)


def _c(v: np.ndarray, like: torch.Tensor):
    """A host coefficient for arithmetic with ``like``: a float, or a per-channel tensor on
    ``like``'s device (a non-blocking copy)."""
    v = np.asarray(v, dtype=np.float64)
    if v.ndim == 0 or v.size == 1:
        return float(v.reshape(-1)[0])
    return to_device(torch.from_numpy(np.ascontiguousarray(v)).to(like.dtype), like.device)


def _context(history, coeffs):
    """``(host_t, host_s, lam_t, lam_s)`` of the current step, or ``None`` where the higher-order
    update does not apply (no host schedule, an infinite lambda at either end)."""
    if history is None or history.host is None or history.i + 1 >= len(history.host):
        return None
    (mu_t, sg_t), (mu_s, sg_s) = history.host[history.i], history.host[history.i + 1]
    lam_t, lam_s = _lam(mu_t, sg_t), _lam(mu_s, sg_s)
    if not (np.all(np.isfinite(lam_t)) and np.all(np.isfinite(lam_s))):
        return None
    return (_arr(mu_t), _arr(sg_t)), (_arr(mu_s), _arr(sg_s)), lam_t, lam_s


def _previous(history, n: int) -> list:
    """The last ``n`` earlier steps with a finite lambda, newest first: ``(lambda, x0, record)``."""
    out = []
    for rec in reversed(history.records):
        if rec.host is None or rec.x0_hat is None:
            break
        lam = _lam(*rec.host)
        if not np.all(np.isfinite(lam)):
            break
        out.append((lam, rec.x0_hat, rec))
        if len(out) == n:
            break
    return out


def _lagrange_integrals(nodes: list[np.ndarray], a: np.ndarray, b: np.ndarray, tau2: float,
                        log_scale: np.ndarray) -> list[np.ndarray]:
    """``exp(log_scale) (1 + tau^2) int_a^b e^{-tau^2 (b - l)} e^{l} L_j(l) dl`` for each Lagrange
    basis polynomial ``L_j`` over ``nodes`` (arrays broadcast over channels), by Gauss-Legendre."""
    half = (b - a) / 2.0
    ls = (a + b) / 2.0 + half * _GL_X.reshape((-1,) + (1,) * np.ndim(a))
    weight = np.exp(log_scale - tau2 * (b - ls) + ls) * (1.0 + tau2)
    out = []
    for j, nj in enumerate(nodes):
        basis = np.ones_like(ls)
        for k, nk in enumerate(nodes):
            if k != j:
                basis = basis * (ls - nk) / (nj - nk)
        out.append(half * np.tensordot(_GL_W, weight * basis, axes=(0, 0)))
    return out


# ----------------------------------------------------------------------------- solvers

class DPMSolverPP2M(Solver):
    """DPM-Solver++(2M): data prediction, deterministic (``eta = 0``) or its SDE form (``eta > 0``);
    second order by the midpoint rule on the last two ``x0_hat`` (k-diffusion's
    ``sample_dpmpp_2m`` / ``sample_dpmpp_2m_sde``)."""

    def __init__(self, name: str, eta: float, temperature: float = 1.0):
        eta = float(eta)
        params = {"eta": eta} if name == "dpmpp_2m_sde" else {}
        super().__init__(name, family.gamma_tau(math.sqrt(eta)), mean="dpmpp" if name == "dpmpp_2m" else "dpmpp-sde",
                         var="sde" if name == "dpmpp_2m" else "posterior", params=params, order=2,
                         temperature=temperature)
        self.eta = eta

    def solve(self, state, eps_hat, coeffs, noise, history, denoise) -> StepOutput:
        ctx = _context(history, coeffs)
        prev = _previous(history, 1) if ctx is not None else []
        if ctx is None or not prev or state.x0_hat is None and eps_hat is None:
            return self.first_order(state, eps_hat, coeffs, noise, history)
        (mu_t, sg_t), (mu_s, sg_s), lam_t, lam_s = ctx
        x_t = state.x_t
        x0 = state.x0_hat if state.x0_hat is not None else family.x0_from_eps(x_t, eps_hat, coeffs.mu_t, coeffs.sigma_t)
        lam_p, x0_p, _ = prev[0]
        h, h_p = lam_s - lam_t, lam_t - lam_p
        r = h_p / h
        eh = np.exp(-self.eta * h)
        a = sg_s / sg_t * eh
        b = mu_s * -np.expm1(-(1.0 + self.eta) * h)
        x_s = _c(a, x_t) * x_t + _c(b, x_t) * x0 + _c(0.5 * b / r, x_t) * (x0 - x0_p)
        if self.eta > 0 and noise is not None:
            x_s = x_s + _c(sg_s * np.sqrt(-np.expm1(-2.0 * self.eta * h) * self.temperature), x_t) * noise
        return StepOutput(x_s, x0)


class SASolver(Solver):
    """SA-Solver: the stochastic Adams predictor of order ``order`` and, for ``order >= 2``, the
    corrector of the same order, which recomputes the step just taken with the ``x0_hat`` the
    network has now given at its end (the same noise), before predicting on."""

    def __init__(self, order: int = 2, tau: float = 1.0, temperature: float = 1.0):
        super().__init__("sa_solver", family.gamma_tau(tau), mean="sa", var="posterior",
                         params={"order": order, "tau": tau}, order=order, temperature=temperature)
        self.tau2 = float(tau) ** 2

    def _stochastic(self, x_from, sg_from, sg_to, lam_from, lam_to, nodes, x0s, noise):
        h = lam_to - lam_from
        bs = _lagrange_integrals(nodes, lam_from, lam_to, self.tau2, np.log(sg_to))
        x = _c(sg_to / sg_from * np.exp(-self.tau2 * h), x_from) * x_from
        for b, x0 in zip(bs, x0s):
            x = x + _c(b, x_from) * x0
        if self.tau2 > 0 and noise is not None:
            x = x + _c(sg_to * np.sqrt(-np.expm1(-2.0 * self.tau2 * h) * self.temperature), x_from) * noise
        return x

    def solve(self, state, eps_hat, coeffs, noise, history, denoise) -> StepOutput:
        ctx = _context(history, coeffs)
        if ctx is None:
            return self.first_order(state, eps_hat, coeffs, noise, history)
        (mu_t, sg_t), (mu_s, sg_s), lam_t, lam_s = ctx
        x_t = state.x_t
        x0 = state.x0_hat if state.x0_hat is not None else family.x0_from_eps(x_t, eps_hat, coeffs.mu_t, coeffs.sigma_t)
        prev = _previous(history, self.order)
        start = None
        if self.order >= 2 and prev and prev[0][2].noise is not None:
            # corrector: the last step again, from its own start, with the x0_hat at its end
            lam_p, _, rec = prev[0]
            nodes = [lam_t] + [p[0] for p in prev[:self.order - 1]]
            x0s = [x0] + [p[1] for p in prev[:self.order - 1]]
            start = self._stochastic(rec.x_t, _arr(rec.host[1]), sg_t, lam_p, lam_t, nodes, x0s, rec.noise)
        if self.order == 1 or not prev:  # (no corrector ran: start is None)
            return self.first_order(state, eps_hat, coeffs, noise, history)
        nodes = [lam_t] + [p[0] for p in prev[:self.order - 1]]
        x0s = [x0] + [p[1] for p in prev[:self.order - 1]]
        x_from = x_t if start is None else start
        x_s = self._stochastic(x_from, sg_t, sg_s, lam_t, lam_s, nodes, x0s, noise)
        return StepOutput(x_s, x0, x_t=start)


class Heun(Solver):
    """Heun's method on the probability-flow ODE in ``x / mu`` against ``sigma / mu`` (Karras et
    al. 2022, Alg. 1 without churn): an Euler step (= DDIM), then the trapezoid with a second
    network call at its end; the last step of the chain is Euler only."""

    calls_per_step = 2

    def __init__(self, temperature: float = 1.0):
        super().__init__("heun", family.gamma_ddim, mean="ddim", var="sde", params={}, order=2,
                         temperature=temperature)

    def calls(self, n_steps: int) -> int:
        return max(2 * int(n_steps) - 1, 0)

    def solve(self, state, eps_hat, coeffs, noise, history, denoise) -> StepOutput:
        euler = self.first_order(state, eps_hat, coeffs, None, history)
        ctx = _context(history, coeffs)
        last = history is None or history.grid is None or history.i + 2 >= len(history.grid)
        if ctx is None or last or denoise is None:
            return euler
        (mu_t, sg_t), (mu_s, sg_s), _, _ = ctx
        x_t, x_e, x0 = state.x_t, euler.x_s, euler.x0_hat
        x0_e = denoise(x_e, state.s, (coeffs.mu_s, coeffs.sigma_s))
        st, ss = sg_t / mu_t, sg_s / mu_s  # sigma / mu at both ends
        # x_s / mu_s = x_t / mu_t + (ss - st) (d_t + d_s) / 2, d = (x / mu - x0) / (sigma / mu)
        d_t_scale, d_s_scale = (ss - st) / (2.0 * st), (ss - st) / (2.0 * ss)
        x_s = (_c(mu_s / mu_t * (1.0 + d_t_scale), x_t) * x_t - _c(mu_s * d_t_scale, x_t) * x0
               + _c(d_s_scale, x_t) * x_e - _c(mu_s * d_s_scale, x_t) * x0_e)
        return StepOutput(x_s, x0)


# --------------------------------------------------------------------------- factories

def make_dpmpp_2m(*, temperature: float = 1.0) -> Solver:
    return DPMSolverPP2M("dpmpp_2m", 0.0, temperature)


def make_dpmpp_2m_sde(*, eta: float = 1.0, temperature: float = 1.0) -> Solver:
    return DPMSolverPP2M("dpmpp_2m_sde", family.check_nonnegative("eta", eta), temperature)


def make_sa_solver(*, order: int = 2, tau: float = 1.0, temperature: float = 1.0) -> Solver:
    if isinstance(order, bool) or order not in (1, 2, 3):
        raise SamplerValueError(f"sa_solver order must be 1, 2 or 3, got {order!r}")
    return SASolver(int(order), family.check_nonnegative("tau", tau), temperature)


def make_heun(*, temperature: float = 1.0) -> Solver:
    return Heun(temperature)


_T = "factor on the step variance (1.0)"
SPECS = [
    SamplerSpec("dpmpp_2m", "DPM-Solver++(2M), deterministic; first order = ddim", make_dpmpp_2m,
                {"temperature": _T}),
    SamplerSpec("dpmpp_2m_sde", "SDE-DPM-Solver++(2M); first order = default at eta = 1", make_dpmpp_2m_sde,
                {"eta": "stochasticity >= 0 (1.0; 0 = dpmpp_2m)", "temperature": _T}),
    SamplerSpec("sa_solver", "SA-Solver predictor-corrector, one call per step; tau 0 = DDIM .. 1 = DDPM "
                ".. large = StoMax's mean", make_sa_solver,
                {"order": "1, 2 or 3 (2)", "tau": "stochasticity >= 0 (1.0)", "temperature": _T}),
    SamplerSpec("heun", "Heun's method on the probability-flow ODE, two calls per step", make_heun,
                {"temperature": _T}),
]


def nfe_of(sampler, n_steps: int, final_calls: int = 1) -> int:
    """Network calls of a chain of ``n_steps`` steps with ``sampler`` plus ``final_calls``
    outside the steps (the t = 0 decode)."""
    calls = sampler.calls(n_steps) if hasattr(sampler, "calls") else int(n_steps)
    return calls + int(final_calls)


def steps_for_nfe(sampler, nfe: int, final_calls: int = 1) -> int:
    """The number of steps whose chain spends ``nfe`` network calls (at most), final calls
    included (Heun: about ``nfe / 2``)."""
    if isinstance(nfe, bool) or not isinstance(nfe, (int, np.integer)) or nfe < 1:
        raise SamplerValueError(f"an NFE budget must be a whole number >= 1, got {nfe!r}")
    n = 1
    while nfe_of(sampler, n + 1, final_calls) <= nfe:
        n += 1
    if nfe_of(sampler, n, final_calls) > nfe:
        raise SamplerValueError(f"{getattr(sampler, 'label', lambda: sampler)()} needs "
                                f"{nfe_of(sampler, 1, final_calls)} network calls for one step; got a budget of {nfe}")
    return n
