"""Sampler objects and the built-in sampler plugin (``default``, ``markov``, ``ddim``, ``stomax``,
``interp``).  The math itself lives in :mod:`stomax.family`.

The built-ins register through the entry-point group ``stomax`` exactly like a third-party
sampler package would: this module is a pluggy plugin (see :mod:`stomax.hookspecs`).
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import torch

from . import family
from .errors import NonFiniteError, SamplerValueError, StomaxWarning
from .hookspecs import hookimpl

#: where the noise of each step comes from (see :mod:`stomax.noise`)
RNG_MODES = ("global", "per_molecule")


@dataclass(frozen=True)
class Coefficients:
    """Schedule values of one step from ``t`` to the less noisy ``s``."""

    mu_t: Any
    sigma_t: Any
    mu_s: Any
    sigma_s: Any


@dataclass(frozen=True)
class SamplerSpec:
    """What a sampler plugin declares: a name, a one-line summary, its parameters and a factory."""

    name: str
    summary: str
    factory: Callable[..., "Sampler"]
    params: Mapping[str, str] = field(default_factory=dict)  # name -> "description (default)"


class Sampler:
    """One member of the family: a mean rule (gamma), a variance rule and a temperature.

    ``step`` is the plain update on tensors; adapters add masks, projections and noise.
    """

    def __init__(
        self,
        name: str,
        gamma_rule: Callable[..., torch.Tensor],
        *,
        mean: str,
        var: str = "sde",
        temperature: float = 1.0,
        rng: str = "global",
        seed: int | None = None,
        params: Mapping[str, Any] | None = None,
        native: bool = False,
        check_finite: bool = True,
    ):
        if var not in family.VARIANCE_RULES:
            raise SamplerValueError(
                f"unknown variance rule var={var!r}; choose one of {sorted(family.VARIANCE_RULES)}")
        try:
            temperature = float(temperature)
        except (TypeError, ValueError):
            raise SamplerValueError(f"temperature must be a number >= 0, got {temperature!r}") from None
        if not (math.isfinite(temperature) and temperature >= 0):
            raise SamplerValueError(f"temperature must be finite and >= 0, got {temperature!r}")
        if rng not in RNG_MODES:
            raise SamplerValueError(f"rng must be one of {RNG_MODES}, got {rng!r}")
        if rng == "per_molecule" and seed is None:
            seed = 0
        self.name = name
        self.mean = mean
        self.var = var
        self.temperature = temperature
        self.rng = rng
        self.seed = None if seed is None else int(seed)
        self.params = dict(params or {})
        self.native = native
        self.check_finite = check_finite
        self._gamma_rule = gamma_rule
        self._var_rule = family.VARIANCE_RULES[var]

    # ------------------------------------------------------------------ coefficients
    def gamma(self, mu_t, sigma_t, mu_s, sigma_s) -> torch.Tensor:
        g = self._gamma_rule(mu_t, sigma_t, mu_s, sigma_s)
        return family.check_gamma(g, sigma_s)

    def variance(self, mu_t, sigma_t, mu_s, sigma_s, gamma, *, t=None, s=None) -> torch.Tensor:
        """Checked step variance.  Rules flagged ``needs_time`` (``unigem_accurate``) also get
        ``mu_t, mu_s`` and the model times ``t``, ``s`` of the step, which must then be given."""
        if getattr(self._var_rule, "needs_time", False):
            if t is None or s is None:
                raise SamplerValueError(
                    f"var={self.var!r} needs the model times t and s of the step (pass t=, s= to "
                    "step()/coefficients(); adapters do this through StepState.t / .s)")
            raw = self._var_rule(sigma_t, sigma_s, gamma, mu_t=mu_t, mu_s=mu_s, t=t, s=s)
        else:
            raw = self._var_rule(sigma_t, sigma_s, gamma)
        v = family.check_variance(raw, sigma_s, sigma_t)
        return v * self.temperature if self.temperature != 1.0 else v

    def coefficients(self, mu_t, sigma_t, mu_s, sigma_s, *, t=None, s=None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(gamma, var)`` of one step, checked (``t``, ``s``: only for time-aware variance rules)."""
        g = self.gamma(mu_t, sigma_t, mu_s, sigma_s)
        return g, self.variance(mu_t, sigma_t, mu_s, sigma_s, g, t=t, s=s)

    # ------------------------------------------------------------------------- step
    def step(self, x_t, eps_hat, mu_t, sigma_t, mu_s, sigma_s, noise=None, *, x0_hat=None, t=None, s=None):
        """``x_s = mu_s x0_hat + gamma eps_hat + sqrt(var) noise`` -- the family's formula only.

        ``x0_hat`` defaults to ``(x_t - sigma_t eps_hat) / mu_t``; pass it where the model
        predicts it directly (BFN, where ``mu_t = 0`` at the start).  Coefficients may be floats
        or tensors broadcastable against ``x_t``; ``t``, ``s`` (the model times of the step) are
        needed only by time-aware variance rules such as ``unigem_accurate``.
        """
        if self.check_finite and not family.all_finite(eps_hat):
            bad = eps_hat[~torch.isfinite(eps_hat)]
            if bad.numel():  # (a finite sum can overflow: then nothing is wrong)
                raise NonFiniteError(
                    f"eps_hat contains a non-finite value ({bad[0].item()}); the network output is "
                    f"broken (sampler {self.name!r}) -- refusing to produce a NaN sample")
        gamma, var = self.coefficients(mu_t, sigma_t, mu_s, sigma_s, t=t, s=s)
        if x0_hat is None:
            x0_hat = family.x0_from_eps(x_t, eps_hat, mu_t, sigma_t)
        return family.family_step(x0_hat, eps_hat, mu_s, gamma, var, noise)

    # -------------------------------------------------------------------- describing
    def config(self) -> dict[str, Any]:
        """JSON-able description (what a manifest records)."""
        return {"name": self.name, "mean": self.mean, "var": self.var,
                "temperature": self.temperature, "rng": self.rng, "seed": self.seed,
                "params": dict(self.params)}

    def label(self) -> str:
        """Short human label, e.g. ``interp(p_prime=0.5)``."""
        extra = {k: v for k, v in self.params.items()}
        if self.var != _DEFAULT_VAR.get(self.name, "sde"):
            extra["var"] = self.var
        if self.temperature != 1.0:
            extra["temperature"] = self.temperature
        if not extra:
            return self.name
        return f"{self.name}(" + ",".join(f"{k}={v}" for k, v in extra.items()) + ")"

    def __repr__(self) -> str:
        return f"<stomax.Sampler {self.label()} mean={self.mean} var={self.var} rng={self.rng}>"

    def __eq__(self, other) -> bool:
        return isinstance(other, Sampler) and self.config() == other.config()

    def __hash__(self) -> int:
        return hash(repr(sorted(self.config().items(), key=str)))


_DEFAULT_VAR = {"default": "posterior"}


def _warn_or_refuse_half_variance(name: str, allow_biased: bool) -> None:
    msg = (f"{name} with var='posterior' drops the posterior spread of x0: with an exact score it "
           "converges to about half the target variance (gamma = 0 with var = sigma_s^2)")
    if not allow_biased:
        raise SamplerValueError(msg + ". Use var='sde' (the paper's default), or pass "
                                "allow_biased=True if you really want this pairing.")
    warnings.warn(msg, StomaxWarning, stacklevel=4)


# ---------------------------------------------------------------------------- factories

def make_default(*, temperature: float = 1.0, rng: str = "global", seed=None) -> Sampler:
    """The model's native rule: Markov mean, posterior variance, upstream RNG order."""
    return Sampler("default", family.gamma_markov, mean="markov", var="posterior",
                   temperature=temperature, rng=rng, seed=seed, native=True)


def make_markov(*, var: str = "sde", temperature: float = 1.0, rng: str = "global", seed=None) -> Sampler:
    return Sampler("markov", family.gamma_markov, mean="markov", var=var,
                   temperature=temperature, rng=rng, seed=seed)


def make_ddim(*, var: str = "sde", temperature: float = 1.0, rng: str = "global", seed=None) -> Sampler:
    # gamma = sigma_s makes both variance rules exactly 0
    return Sampler("ddim", family.gamma_ddim, mean="ddim", var=var,
                   temperature=temperature, rng=rng, seed=seed)


def make_stomax(*, var: str = "sde", temperature: float = 1.0, rng: str = "global", seed=None,
                allow_biased: bool = False) -> Sampler:
    if var == "posterior":
        _warn_or_refuse_half_variance("stomax", allow_biased)
    return Sampler("stomax", family.gamma_stomax, mean="stomax", var=var,
                   temperature=temperature, rng=rng, seed=seed)


def make_interp(*, p_prime=None, p_double_prime=None, var: str = "sde", temperature: float = 1.0,
                rng: str = "global", seed=None, allow_biased: bool = False) -> Sampler:
    if (p_prime is None) == (p_double_prime is None):
        raise SamplerValueError(
            "interp needs exactly one of p_prime (StoMax<->Markov: 0 = StoMax, 1 = Markov) or "
            f"p_double_prime (Markov<->DDIM: 1 = Markov, 0 = DDIM); got p_prime={p_prime!r}, "
            f"p_double_prime={p_double_prime!r}")
    if p_prime is not None:
        family.check_unit_interval("p_prime", p_prime)
        p = float(p_prime)
        if var == "posterior" and p == 0.0:
            _warn_or_refuse_half_variance("interp(p_prime=0)", allow_biased)
        return Sampler("interp", family.gamma_p_prime(p), mean="stomax-markov", var=var,
                       temperature=temperature, rng=rng, seed=seed, params={"p_prime": p})
    family.check_unit_interval("p_double_prime", p_double_prime)
    p = float(p_double_prime)
    return Sampler("interp", family.gamma_p_double_prime(p), mean="markov-ddim", var=var,
                   temperature=temperature, rng=rng, seed=seed, params={"p_double_prime": p})


_COMMON = {
    "var": "variance rule: sde (default), posterior, unigem, unigem_accurate",
    "temperature": "factor on the variance (1.0)",
    "rng": "global (upstream torch RNG order, default) or per_molecule",
    "seed": "run seed for rng=per_molecule (0)",
}

BUILTIN_SPECS = [
    SamplerSpec("default", "the model's native rule: Markov mean + posterior variance (DDPM / BFN)",
                make_default, {k: v for k, v in _COMMON.items() if k != "var"}),
    SamplerSpec("markov", "Markov mean gamma = mu_t sigma_s^2 / (mu_s sigma_t)", make_markov, _COMMON),
    SamplerSpec("ddim", "deterministic mean gamma = sigma_s (variance 0)", make_ddim, _COMMON),
    SamplerSpec("stomax", "maximally stochastic mean gamma = 0", make_stomax,
                {**_COMMON, "allow_biased": "permit var=posterior, which halves the variance (False)"}),
    SamplerSpec("interp", "gamma = p' gamma_markov (StoMax<->Markov) or "
                "p'' gamma_markov + (1-p'') sigma_s (Markov<->DDIM)", make_interp,
                {"p_prime": "in [0,1]: 0 = StoMax, 1 = Markov",
                 "p_double_prime": "in [0,1]: 1 = Markov, 0 = DDIM", **_COMMON,
                 "allow_biased": "permit p_prime=0 with var=posterior (False)"}),
]


# ------------------------------------------------------------------------ plugin hooks

@hookimpl
def stomax_samplers():
    return list(BUILTIN_SPECS)


@hookimpl(trylast=True)
def step(state, eps_hat, coeffs, noise, sampler):
    """Built-in update: any :class:`Sampler` steps with its own family formula."""
    if not isinstance(sampler, Sampler):
        return None
    return sampler.step(state.x_t, eps_hat, coeffs.mu_t, coeffs.sigma_t, coeffs.mu_s,
                        coeffs.sigma_s, noise, x0_hat=state.x0_hat, t=state.t, s=state.s)
