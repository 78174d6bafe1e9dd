"""The sampler family, as pure tensor functions.  This is the one file with the StoMax update.

Forward process ``x_t = mu_t x0 + sigma_t eps``.  One reverse step from ``t`` to a less noisy
``s`` (paper "Revisiting Sampling Strategies for Molecular Generation", Sec. 2.2-2.3)::

    x0_hat = (x_t - sigma_t eps_hat) / mu_t
    x_s    = mu_s x0_hat + gamma eps_hat + sqrt(var) z

which equals the paper's ``x_s = (mu_s/mu_t) x_t - ((mu_s/mu_t) sigma_t - gamma) eps_hat + sqrt(var) z``.
The x0-form stays finite where ``mu_t -> 0`` (the start of a Bayesian flow network), where the
caller passes ``x0_hat`` directly.

Mean rules (``gamma``):

==================  ==============================================  =======================
name                gamma                                           paper setting
==================  ==============================================  =======================
``markov``          ``mu_t sigma_s^2 / (mu_s sigma_t)``             DDPM / BFN native
``ddim``            ``sigma_s``                                     deterministic (DDIM)
``stomax``          ``0``                                           maximally stochastic
``p_prime``         ``p' * gamma_markov``                           StoMax <-> Markov
``p_double_prime``  ``p'' gamma_markov + (1 - p'') sigma_s``        Markov <-> DDIM
``tau``             ``sigma_s (gamma_markov / sigma_s)^(tau^2)``    SA-Solver: DDIM .. StoMax
==================  ==============================================  =======================

Variance rules (``var``), all multiplied by a temperature factor:

* ``sde``: ``2 sigma_t (sigma_s - gamma)`` -- the exact discrete reverse SDE (paper default).
* ``posterior``: ``sigma_s^2 - gamma^2`` -- marginal-consistent (DDIM-style); with ``markov``
  this is exactly the DDPM / EDM / GeoBFN native posterior variance.
* ``unigem``: ``2 sigma_t sigma_s`` -- UniGEM's ``--optimal_sampling`` approximation of the
  StoMax ``sde`` variance (its code draws ``sqrt(2 sigma_t sigma_s) z``; the small-step limit
  of ``sde`` at ``gamma = 0``).  UniGEM's BFN ``sample_bfn_optimal_sampling`` uses this one.
* ``unigem_accurate``: the "accurate version" in UniGEM's diffusion ``sample_p_zs_given_zt``
  with ``--optimal_sampling 1``, specific to the ``polynomial_2`` schedule
  (``alpha_t ~ 1 - t^2``): ``2 sigma_t^2 (mu_s - 2 t dt) / mu_t - 2 sigma_t sigma_t' dt`` with
  ``sigma_t' = 2 t (1 - t^2) / sigma_t`` and ``dt = t - s``, falling back to ``2 sigma_t sigma_s``
  where that is not positive (near t = 1).  It needs the step times ``t``, ``s`` (model time in
  [0, 1]), which every variance rule receives as keywords (with ``mu_t``, ``mu_s``) and the
  others ignore.
  ``stomax`` with ``var="unigem_accurate"`` reproduces UniGEM's own ``--optimal_sampling 1``
  samples; ``var="sde"`` is the paper's exact discrete variance for the same mean.

Every function here takes and returns tensors (or Python floats broadcast against them) and
does nothing else: no masks, no projections, no randomness.

Checks and the device.  A check reads a value on the host, which on a GPU stalls the stream.
Each check therefore takes ``flags``: ``None`` (the default) raises at once with its message;
a list collects the failure condition as a 0-dim boolean tensor where the values live, read
later in one go (:func:`stomax.loop.validate`, once per chain before the first network call);
:data:`UNCHECKED` computes nothing (a chain whose grid was validated).  The clamps of round-off
(``gamma`` into ``[0, sigma_s]``, ``var >= 0``) are elementwise and run in every mode.
"""
from __future__ import annotations

import math
from typing import Callable, Union

import torch

from .errors import SamplerValueError

Number = Union[float, torch.Tensor]

#: relative tolerance under which ``var < 0`` or ``gamma > sigma_s`` is taken as round-off
ROUNDOFF = 1e-5

#: ``flags=UNCHECKED``: skip a check's condition entirely (the chain was validated up front)
class _Unchecked:
    def __repr__(self) -> str:
        return "stomax.family.UNCHECKED"


UNCHECKED = _Unchecked()


def _failed(bad: torch.Tensor, flags) -> bool:
    """``True`` when the check must raise now: eager mode (``flags is None``) and ``bad`` anywhere.
    In collecting mode the condition is appended unread; with :data:`UNCHECKED` it is dropped."""
    if flags is None:
        return bool(bad.any())
    if flags is not UNCHECKED:
        flags.append(bad.any())
    return False


def _t(x: Number, like: torch.Tensor | None = None) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x
    dtype = like.dtype if like is not None and like.is_floating_point() else torch.float64
    device = like.device if like is not None else None
    return torch.as_tensor(x, dtype=dtype, device=device)


# --------------------------------------------------------------------------- mean rules (gamma)

def gamma_markov(mu_t: Number, sigma_t: Number, mu_s: Number, sigma_s: Number) -> torch.Tensor:
    """DDPM / BFN native: ``mu_t sigma_s^2 / (mu_s sigma_t)``.

    At ``mu_t = sigma_t = 0`` (the BFN prior) the limit is 0, which is returned.
    """
    mu_t, sigma_t, mu_s, sigma_s = (_t(v) for v in (mu_t, sigma_t, mu_s, sigma_s))
    num = mu_t * sigma_s**2
    den = mu_s * sigma_t
    safe = torch.where(den == 0, torch.ones_like(den), den)
    return torch.where(num == 0, torch.zeros_like(num * safe), num / safe)


def gamma_ddim(mu_t: Number, sigma_t: Number, mu_s: Number, sigma_s: Number) -> torch.Tensor:
    """Deterministic (DDIM): ``sigma_s``."""
    return _t(sigma_s) * torch.ones_like(_t(mu_t))


def gamma_stomax(mu_t: Number, sigma_t: Number, mu_s: Number, sigma_s: Number) -> torch.Tensor:
    """Maximally stochastic (StoMax): ``0``."""
    return torch.zeros_like(_t(sigma_s) * _t(mu_t))


def gamma_p_prime(p_prime: float) -> Callable[..., torch.Tensor]:
    """StoMax <-> Markov: ``p' * gamma_markov`` (p' = 0 is StoMax, p' = 1 is Markov)."""
    check_unit_interval("p_prime", p_prime)

    def rule(mu_t, sigma_t, mu_s, sigma_s):
        return p_prime * gamma_markov(mu_t, sigma_t, mu_s, sigma_s)

    return rule


def gamma_p_double_prime(p_double_prime: float) -> Callable[..., torch.Tensor]:
    """Markov <-> DDIM: ``p'' gamma_markov + (1 - p'') sigma_s`` (p'' = 1 Markov, 0 DDIM)."""
    check_unit_interval("p_double_prime", p_double_prime)

    def rule(mu_t, sigma_t, mu_s, sigma_s):
        g_m = gamma_markov(mu_t, sigma_t, mu_s, sigma_s)
        return p_double_prime * g_m + (1.0 - p_double_prime) * _t(sigma_s)

    return rule


def gamma_tau(tau: float) -> Callable[..., torch.Tensor]:
    """SA-Solver's stochasticity axis (Xue et al. 2023, Prop. 4.1) as a mean rule:
    ``sigma_s (gamma_markov / sigma_s)^(tau^2)`` = ``sigma_s exp(-tau^2 h)`` with ``h = lambda_s -
    lambda_t``, ``lambda = log(mu / sigma)``; with the ``posterior`` variance this is the
    first-order SA-Solver step.  ``tau = 0`` is DDIM, ``tau = 1`` Markov (DDPM), ``tau -> inf``
    StoMax's mean (gamma -> 0), there with the posterior variance ``sigma_s^2`` (not StoMax's
    ``sde`` variance)."""
    tau2 = float(tau) ** 2

    def rule(mu_t, sigma_t, mu_s, sigma_s):
        s = _t(sigma_s)
        if tau2 == 0.0:
            return gamma_ddim(mu_t, sigma_t, mu_s, sigma_s)
        if tau2 == 1.0:
            return gamma_markov(mu_t, sigma_t, mu_s, sigma_s)
        ratio = gamma_markov(mu_t, sigma_t, mu_s, sigma_s) / torch.where(s == 0, torch.ones_like(s), s)
        return torch.where(s == 0, torch.zeros_like(ratio), s * ratio.clamp(min=0.0) ** tau2)

    return rule


# ------------------------------------------------------------------------ variance rules (var)

def var_sde(sigma_t: Number, sigma_s: Number, gamma: Number, **_) -> torch.Tensor:
    """Exact discrete reverse SDE (paper Eq. 8): ``2 sigma_t (sigma_s - gamma)``."""
    return 2.0 * _t(sigma_t) * (_t(sigma_s) - _t(gamma))


def var_posterior(sigma_t: Number, sigma_s: Number, gamma: Number, **_) -> torch.Tensor:
    """Marginal-consistent (DDIM-style): ``sigma_s^2 - gamma^2``."""
    return _t(sigma_s) ** 2 - _t(gamma) ** 2


def var_unigem(sigma_t: Number, sigma_s: Number, gamma: Number, **_) -> torch.Tensor:
    """UniGEM ``--optimal_sampling`` approximation: ``2 sigma_t sigma_s`` (ignores gamma)."""
    return 2.0 * _t(sigma_t) * _t(sigma_s) * torch.ones_like(_t(gamma))


def var_unigem_accurate(sigma_t: Number, sigma_s: Number, gamma: Number, *, mu_t: Number,
                        mu_s: Number, t: Number | None, s: Number | None) -> torch.Tensor:
    """UniGEM ``--optimal_sampling 1`` "accurate version" (``polynomial_2`` schedule only).

    ``2 sigma_t^2 (mu_s + alpha_t' dt) / mu_t - 2 sigma_t sigma_t' dt`` with ``alpha_t' = -2 t``,
    ``sigma_t' = 2 t (1 - t^2) / sigma_t``, ``dt = t - s``; where that is not positive,
    ``2 sigma_t sigma_s`` (as UniGEM does).  Ignores ``gamma`` (UniGEM pairs it with gamma = 0).
    Evaluated in UniGEM's operation order so the values agree bit for bit.
    """
    if t is None or s is None:
        raise SamplerValueError("var='unigem_accurate' needs the model times t and s of the step "
                                "(pass t=, s= to step() / coefficients())")
    sigma_t, sigma_s, mu_t, mu_s, t, s = (_t(v) for v in (sigma_t, sigma_s, mu_t, mu_s, t, s))
    alpha_t_dot = -2 * t
    sigma_t_dot = 2 * t * (1 - t**2) / sigma_t
    delta_t = t - s
    v = 2 * sigma_t**2 * (mu_s + alpha_t_dot * delta_t) / mu_t - 2 * sigma_t * sigma_t_dot * delta_t
    fallback = 2 * sigma_t * sigma_s
    v, fallback = torch.broadcast_tensors(v, fallback * torch.ones_like(_t(gamma)))
    return torch.where(v > 0, v, fallback)


#: every rule is called as ``rule(sigma_t, sigma_s, gamma, mu_t=, mu_s=, t=, s=)``
VARIANCE_RULES: dict[str, Callable[..., torch.Tensor]] = {
    "sde": var_sde,
    "posterior": var_posterior,
    "unigem": var_unigem,
    "unigem_accurate": var_unigem_accurate,
}


# ------------------------------------------------------------------------------- checks

def check_nonnegative(name: str, value) -> float:
    """``value`` as a finite float >= 0, or one error naming ``name``."""
    if isinstance(value, bool):
        raise SamplerValueError(f"{name} must be a number >= 0, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise SamplerValueError(f"{name} must be a number >= 0, got {value!r}") from None
    if not (math.isfinite(v) and v >= 0):
        raise SamplerValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return v


def check_unit_interval(name: str, value: float) -> None:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise SamplerValueError(f"{name} must be a number in [0, 1], got {value!r}") from None
    if not (0.0 <= v <= 1.0):
        raise SamplerValueError(f"{name} must lie in [0, 1], got {value!r}")


def check_gamma(gamma: torch.Tensor, sigma_s: Number, *, flags=None) -> torch.Tensor:
    """Enforce ``0 <= gamma <= sigma_s``: clamp round-off, reject real violations."""
    sigma_s = _t(sigma_s, gamma)
    if flags is not UNCHECKED:
        tol = ROUNDOFF * sigma_s.abs() + 1e-12
        bad = (gamma < -tol) | (gamma > sigma_s + tol) | torch.isnan(gamma)
    if flags is not UNCHECKED and _failed(bad, flags):
        g, s = torch.broadcast_tensors(gamma, sigma_s)
        i = int(torch.nonzero(bad.expand_as(g).flatten())[0])
        g, s = g.flatten()[i].item(), s.flatten()[i].item()
        if g != g:
            raise SamplerValueError("gamma is NaN: the schedule values mu / sigma are not finite, or mu_s = 0")
        raise SamplerValueError(
            f"gamma must satisfy 0 <= gamma <= sigma_s, got gamma={g:.6g} with sigma_s={s:.6g}: "
            "the signal-to-noise ratio mu/sigma must increase from t to s (is the time grid reversed?)")
    return torch.where(gamma > sigma_s, sigma_s, gamma.clamp(min=0.0))


def check_variance(var: torch.Tensor, sigma_s: Number, sigma_t: Number, *, flags=None) -> torch.Tensor:
    """Enforce ``var >= 0``: clamp tiny negative round-off, reject real violations."""
    if flags is UNCHECKED:
        return torch.clamp(var, min=0.0)
    scale = torch.clamp(_t(sigma_s, var) ** 2 + _t(sigma_t, var) ** 2, min=1e-12)
    if _failed(torch.isnan(var), flags):
        raise SamplerValueError("the step variance is NaN: check the schedule values")
    if _failed(var < -ROUNDOFF * scale, flags):
        raise SamplerValueError(
            f"the step variance is negative ({var.min().item():.6g}): gamma exceeds what the "
            "chosen variance rule allows")
    return torch.clamp(var, min=0.0)


def check_schedule(mu_t: Number, sigma_t: Number, mu_s: Number, sigma_s: Number, *, t=None,
                   s=None, flags=None) -> None:
    """One step's schedule values: finite, ``mu, sigma >= 0`` and a signal-to-noise ratio
    ``mu / sigma`` that increases from ``t`` to ``s`` (``sigma = 0`` is infinite SNR, ``mu =
    sigma = 0`` -- a BFN prior -- is zero).  Catches reversed and zero-length steps for every
    mean rule (``gamma = 0`` alone never fails the gamma check).  Equal SNR is accepted only
    when the model times ``t != s`` are given (a schedule evaluated in float32 near its end can
    round two neighbouring grid points to one value, as UniGEM's own BFN code does)."""
    if flags is UNCHECKED:
        return
    vals = {"mu_t": _t(mu_t), "sigma_t": _t(sigma_t), "mu_s": _t(mu_s), "sigma_s": _t(sigma_s)}
    for name, v in vals.items():
        if _failed(~torch.isfinite(v), flags):
            raise SamplerValueError(f"{name} is not finite ({v.flatten()[~torch.isfinite(v.flatten())][0].item()}): "
                                    "the schedule values of the step must be finite numbers")
        if _failed(v < 0, flags):
            raise SamplerValueError(f"{name} is negative ({v.min().item():.6g}): schedule values are >= 0")

    def snr(mu, sigma):
        inf = torch.full_like(mu * sigma, float("inf"))
        safe = torch.where(sigma == 0, torch.ones_like(sigma), sigma)
        return torch.where(sigma == 0, torch.where(mu == 0, torch.zeros_like(inf), inf), mu / safe)

    a, b = snr(vals["mu_t"], vals["sigma_t"]), snr(vals["mu_s"], vals["sigma_s"])
    if t is not None and s is not None:  # equal SNR is allowed only between distinct model times
        bad = ~(b >= a) | ((b == a) & (_t(t) == _t(s)))
    else:
        bad = ~(b > a)
    if _failed(bad, flags):
        a, b, bad = torch.broadcast_tensors(a, b, bad)
        i = int(torch.nonzero(bad.flatten())[0])
        raise SamplerValueError(
            f"the signal-to-noise ratio mu/sigma must increase from t to s, got {a.flatten()[i].item():.6g} "
            f"-> {b.flatten()[i].item():.6g}: the step is reversed or has zero length (time grids run "
            "from pure noise to data)")


# ------------------------------------------------------------------------------- the step

def all_finite(x: torch.Tensor) -> bool:
    """One cheap pass: a NaN or an infinity anywhere makes the sum non-finite.  Reads the
    device: for checks off the reverse chain (a chain accumulates
    :func:`finite_flag` instead)."""
    return bool(torch.isfinite(x.sum())) if x.is_floating_point() else True


def finite_flag(x: torch.Tensor) -> torch.Tensor:
    """``all(isfinite(x))`` as a 0-dim boolean tensor on ``x``'s device, unread."""
    return torch.isfinite(x).all()


def _coef(x: Number, like: torch.Tensor) -> torch.Tensor:
    """A coefficient for arithmetic with ``like``: a per-element coefficient tensor is used in
    ``like``'s dtype, as a scalar is (so float64 schedule values never promote a float32 sample)."""
    v = _t(x, like)
    return v.to(like.dtype) if v.dim() and v.dtype != like.dtype and like.is_floating_point() else v


def x0_from_eps(x_t: torch.Tensor, eps_hat: torch.Tensor, mu_t: Number, sigma_t: Number) -> torch.Tensor:
    """``x0_hat = (x_t - sigma_t eps_hat) / mu_t``."""
    return (x_t - _coef(sigma_t, x_t) * eps_hat) / _coef(mu_t, x_t)


def family_step(
    x0_hat: torch.Tensor,
    eps_hat: torch.Tensor,
    mu_s: Number,
    gamma: Number,
    var: Number,
    noise: torch.Tensor | None,
) -> torch.Tensor:
    """The update in x0-form: ``x_s = mu_s x0_hat + gamma eps_hat + sqrt(var) z``."""
    x_s = _coef(mu_s, x0_hat) * x0_hat + _coef(gamma, x0_hat) * eps_hat
    if noise is None:
        return x_s
    var = _t(var, x0_hat)
    if var.device.type == "cpu":  # a host value: decide here (a zero variance adds nothing, not +0)
        return x_s + _coef(torch.sqrt(var), x0_hat) * noise if bool((var > 0).any()) else x_s
    # a device value: decide per element on the device (no host read)
    return torch.where(var > 0, x_s + _coef(torch.sqrt(var), x0_hat) * noise, x_s)
