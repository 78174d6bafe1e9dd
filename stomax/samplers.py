"""Sampler objects and their factories (``default``, ``markov``, ``ddim``, ``stomax``, ``interp``).
The math itself lives in :mod:`stomax.family`, the types the hooks exchange in
:mod:`stomax.contract`, the hook implementations in :mod:`stomax.builtin`.

A :class:`Sampler` is pure: a mean rule (gamma), a variance rule and a temperature, with a
config that round-trips (``Sampler.from_config(s.config()) == s``).  Where the noise comes from
(the global torch RNG in upstream order, or per-molecule generators) is an argument of the loop
(:mod:`stomax.loop`), of :func:`stomax.use` and of ``sample_molecules``, never of the sampler.

"""
from __future__ import annotations

import numbers
import warnings
from typing import Any, Callable, Mapping

import torch

from . import family
from .contract import Coefficients, SamplerSpec, StepOutput  # noqa: F401 - part of this module's names
from .errors import NonFiniteError, SamplerValueError, StomaxWarning


def _tensor_arg(name: str, value):
    """A step argument as a float or tensor; anything else is one clear error naming it."""
    if isinstance(value, torch.Tensor):
        if value.is_complex() or value.dtype == torch.bool:
            raise SamplerValueError(f"{name} must be a real number or tensor, got dtype {value.dtype}")
        return value
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        kind = type(value).__name__
        hint = " (convert numpy arrays with torch.as_tensor)" if kind == "ndarray" else ""
        raise SamplerValueError(f"{name} must be a number or a torch tensor, got {kind} {value!r:.40}{hint}")
    return float(value)


class Sampler:
    """One member of the family: a mean rule (gamma), a variance rule and a temperature.

    :meth:`step` is the plain update on tensors; :meth:`step_output` the same with the
    typed :class:`StepOutput` the ``step`` hook returns.  Masks, projections and noise are the
    loop's (:mod:`stomax.loop`).
    """

    #: the step spacing an ``auto`` grid gets (the family: the model's own, uniform grid)
    default_spacing = "uniform"

    def __init__(self, name: str, gamma_rule: Callable[..., torch.Tensor], *, mean: str,
                 var: str = "sde", temperature: float = 1.0, params: Mapping[str, Any] | None = None):
        if var not in family.VARIANCE_RULES:
            raise SamplerValueError(
                f"unknown variance rule var={var!r}; choose one of {sorted(family.VARIANCE_RULES)}")
        temperature = family.check_nonnegative("temperature", temperature)
        self.name = name
        self.mean = mean
        self.var = var
        self.temperature = temperature
        self.params = dict(params or {})
        self._gamma_rule = gamma_rule
        self._var_rule = family.VARIANCE_RULES[var]

    @property
    def native(self) -> bool:
        """True for ``default``: the model's own rule, so adapters keep native-only details
        (GeoBFN's sender clamp)."""
        return self.name == "default"

    # ------------------------------------------------------------------ coefficients
    def gamma(self, mu_t, sigma_t, mu_s, sigma_s, *, flags=None) -> torch.Tensor:
        """Checked mean coefficient (``flags``: see :mod:`stomax.family`, "Checks and the device")."""
        g = self._gamma_rule(mu_t, sigma_t, mu_s, sigma_s)
        return family.check_gamma(g, sigma_s, flags=flags)

    def variance(self, mu_t, sigma_t, mu_s, sigma_s, gamma, *, t=None, s=None, flags=None) -> torch.Tensor:
        """Checked step variance (``t``, ``s``: the model times, needed by ``unigem_accurate``)."""
        raw = self._var_rule(sigma_t, sigma_s, gamma, mu_t=mu_t, mu_s=mu_s, t=t, s=s)
        v = family.check_variance(raw, sigma_s, sigma_t, flags=flags)
        return v * self.temperature if self.temperature != 1.0 else v

    def coefficients(self, mu_t, sigma_t, mu_s, sigma_s, *, t=None, s=None,
                     flags=None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(gamma, var)`` of one step, checked (``t``, ``s``: only for time-aware variance rules)."""
        g = self.gamma(mu_t, sigma_t, mu_s, sigma_s, flags=flags)
        return g, self.variance(mu_t, sigma_t, mu_s, sigma_s, g, t=t, s=s, flags=flags)

    def validate(self, mu_t, sigma_t, mu_s, sigma_s, *, t=None, s=None, flags=None) -> None:
        """The value checks of one step (schedule, gamma, variance) without stepping: what the
        loop runs once per chain for every step of the grid (``flags``: collect, don't read)."""
        family.check_schedule(mu_t, sigma_t, mu_s, sigma_s, t=t, s=s, flags=flags)
        self.coefficients(mu_t, sigma_t, mu_s, sigma_s, t=t, s=s, flags=flags)

    # ------------------------------------------------------------------------- step
    def step(self, x_t, eps_hat, mu_t, sigma_t, mu_s, sigma_s, noise=None, *, x0_hat=None, t=None, s=None):
        """``x_s = mu_s x0_hat + gamma eps_hat + sqrt(var) noise`` -- the family's formula only.

        ``x0_hat`` defaults to ``(x_t - sigma_t eps_hat) / mu_t``; pass it where the model
        predicts it directly (BFN, where ``mu_t = 0`` at the start).  Coefficients may be floats
        or tensors broadcastable against ``x_t``; ``t``, ``s`` (the model times of the step) are
        needed only by time-aware variance rules such as ``unigem_accurate``.  Bad input (wrong
        types or shapes, non-finite values, a reversed or zero-length step) raises one
        :class:`~stomax.errors.SamplerValueError` / :class:`~stomax.errors.NonFiniteError`.
        """
        return self.step_output(x_t, eps_hat, mu_t, sigma_t, mu_s, sigma_s, noise,
                                x0_hat=x0_hat, t=t, s=s).x_s

    def step_output(self, x_t, eps_hat, mu_t, sigma_t, mu_s, sigma_s, noise=None, *, x0_hat=None,
                    t=None, s=None, validate: bool = True) -> StepOutput:
        """:meth:`step` returning the typed :class:`StepOutput` (``x_s``, ``x0_hat``).

        ``validate=False``: the caller has validated this step's values already and watches
        finiteness itself (:mod:`stomax.loop` does both once per chain), so nothing here reads
        the device; types and shapes are still checked (they need no values)."""
        for name, v in (("x_t", x_t), ("eps_hat", eps_hat), ("noise", noise), ("x0_hat", x0_hat)):
            if v is not None and not isinstance(v, torch.Tensor):
                raise SamplerValueError(f"{name} must be a torch tensor, got {type(v).__name__}"
                                        + (" (use torch.as_tensor)" if type(v).__name__ == "ndarray" else ""))
            if v is not None and not v.is_floating_point():
                raise SamplerValueError(f"{name} must be a floating-point tensor, got dtype {v.dtype}")
        for name, v in (("eps_hat", eps_hat), ("noise", noise), ("x0_hat", x0_hat)):
            if v is not None and v.shape != x_t.shape:
                raise SamplerValueError(f"{name} has shape {tuple(v.shape)} but x_t has {tuple(x_t.shape)}: "
                                        "they must match exactly (no broadcasting of samples or noise)")
        mu_t, sigma_t, mu_s, sigma_s = (_tensor_arg(n, v) for n, v in
                                        (("mu_t", mu_t), ("sigma_t", sigma_t), ("mu_s", mu_s), ("sigma_s", sigma_s)))
        for name, v in (("mu_t", mu_t), ("sigma_t", sigma_t), ("mu_s", mu_s), ("sigma_s", sigma_s)):
            if isinstance(v, torch.Tensor) and v.dim():
                try:
                    shape = torch.broadcast_shapes(v.shape, x_t.shape)
                except RuntimeError:
                    shape = None
                if shape != x_t.shape:
                    raise SamplerValueError(
                        f"{name} has shape {tuple(v.shape)}, which does not broadcast against x_t's "
                        f"{tuple(x_t.shape)}: pass a number, a 0-dim tensor, or one value per molecule "
                        f"shaped ({x_t.shape[0]}, 1, 1)" if x_t.dim() == 3 else
                        f"{name} has shape {tuple(v.shape)}, which does not broadcast against x_t's "
                        f"{tuple(x_t.shape)}")
        if not validate:
            gamma, var = self.coefficients(mu_t, sigma_t, mu_s, sigma_s, t=t, s=s, flags=family.UNCHECKED)
            if x0_hat is None:
                x0_hat = family.x0_from_eps(x_t, eps_hat, mu_t, sigma_t)
            return StepOutput(family.family_step(x0_hat, eps_hat, mu_s, gamma, var, noise), x0_hat)
        for name, v in (("x_t", x_t), ("eps_hat", eps_hat), ("noise", noise), ("x0_hat", x0_hat)):
            if v is not None and not family.all_finite(v):
                bad = v[~torch.isfinite(v)]
                if bad.numel():  # (a finite sum can overflow: then nothing is wrong)
                    what = "the network output is broken" if name == "eps_hat" else "fix the input"
                    raise NonFiniteError(f"{name} contains a non-finite value ({bad[0].item()}): {what}; "
                                         f"sampler {self.label()} refuses to produce a NaN sample")
        family.check_schedule(mu_t, sigma_t, mu_s, sigma_s, t=t, s=s)
        gamma, var = self.coefficients(mu_t, sigma_t, mu_s, sigma_s, t=t, s=s)
        if x0_hat is None:
            if bool((family._t(mu_t) == 0).any()):
                raise SamplerValueError("mu_t = 0: x0_hat = (x_t - sigma_t eps_hat) / mu_t is undefined; "
                                        "pass x0_hat= (a model that predicts x0, e.g. a BFN at t = 0)")
            x0_hat = family.x0_from_eps(x_t, eps_hat, mu_t, sigma_t)
        x_s = family.family_step(x0_hat, eps_hat, mu_s, gamma, var, noise)
        if not family.all_finite(x_s):
            raise NonFiniteError(f"sampler {self.label()} produced a non-finite x_s: the values overflow "
                                 f"{x_t.dtype} (|x_t| up to {x_t.abs().max().item():.3g}, |eps_hat| up to "
                                 f"{eps_hat.abs().max().item():.3g})")
        return StepOutput(x_s, x0_hat)

    # -------------------------------------------------------------------- describing
    def config(self) -> dict[str, Any]:
        """JSON-able description (what a manifest records); :meth:`from_config` rebuilds it."""
        return {"name": self.name, "mean": self.mean, "var": self.var,
                "temperature": self.temperature, "params": dict(self.params)}

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> "Sampler":
        """The sampler a :meth:`config` describes (through the registry, so plugin samplers too)."""
        from .plugins import make_sampler

        config = dict(config)
        name = config.get("name")
        if not isinstance(name, str):
            raise SamplerValueError(f"a sampler config needs a 'name', got {config!r}")
        kwargs = dict(config.get("params") or {})
        if config.get("var") is not None and config["var"] != _DEFAULT_VAR.get(name, "sde"):
            kwargs["var"] = config["var"]
        if config.get("temperature", 1.0) != 1.0:
            kwargs["temperature"] = config["temperature"]
        s = make_sampler(name, **kwargs)
        if config.get("mean") is not None and s.mean != config["mean"]:
            raise SamplerValueError(f"sampler config {config!r} does not round-trip: the registered "
                                    f"{name!r} has mean {s.mean!r}")
        return s

    def label(self) -> str:
        """Short human label, e.g. ``interp(p_prime=0.5)``."""
        extra = dict(self.params)
        if self.var != _DEFAULT_VAR.get(self.name, "sde"):
            extra["var"] = self.var
        if self.temperature != 1.0:
            extra["temperature"] = self.temperature
        if not extra:
            return self.name
        return f"{self.name}(" + ",".join(f"{k}={v}" for k, v in extra.items()) + ")"

    def __repr__(self) -> str:
        return f"<stomax.Sampler {self.label()} mean={self.mean} var={self.var}>"

    def __eq__(self, other) -> bool:
        return isinstance(other, Sampler) and self.config() == other.config()

    def __hash__(self) -> int:
        return hash(repr(sorted(self.config().items(), key=str)))


_DEFAULT_VAR = {"default": "posterior", "dpmpp_2m_sde": "posterior", "sa_solver": "posterior"}


class ChannelSplit:
    """Different samplers on consecutive channel groups of one state: ``parts`` is
    ``[(n_channels, sampler), ...]`` covering the last dimension in order; the coefficients
    are per-channel tensors (last dimension) or scalars.  Used where an upstream updates two
    variables of one state by different rules (UniGEM's BFN optimal sampling keeps the native
    rule for the charge)."""

    def __init__(self, parts):
        self.parts = [(int(w), s) for w, s in parts]

    @property
    def native(self) -> bool:
        return all(s.native for _, s in self.parts)

    def label(self) -> str:
        return "+".join(s.label() for _, s in self.parts)

    def _slices(self, *tensors):
        at = 0
        for w, s in self.parts:
            yield s, [v[..., at:at + w] if isinstance(v, torch.Tensor) and v.dim() else v for v in tensors]
            at += w

    def step_output(self, x_t, eps_hat, mu_t, sigma_t, mu_s, sigma_s, noise=None, *, x0_hat=None,
                    t=None, s=None, validate: bool = True) -> StepOutput:
        outs = [smp.step_output(*args[:7], x0_hat=args[7], t=t, s=s, validate=validate) for smp, args in
                self._slices(x_t, eps_hat, mu_t, sigma_t, mu_s, sigma_s, noise, x0_hat)]
        return StepOutput(torch.cat([o.x_s for o in outs], -1), torch.cat([o.x0_hat for o in outs], -1))

    def validate(self, mu_t, sigma_t, mu_s, sigma_s, *, t=None, s=None, flags=None) -> None:
        for smp, (a, b, c, d) in self._slices(mu_t, sigma_t, mu_s, sigma_s):
            smp.validate(a, b, c, d, t=t, s=s, flags=flags)

    def __repr__(self) -> str:
        return f"<stomax.ChannelSplit {self.label()}>"


def _warn_or_refuse_half_variance(name: str, allow_biased: bool) -> None:
    msg = (f"{name} with var='posterior' drops the posterior spread of x0: with an exact score it "
           "converges to about half the target variance (gamma = 0 with var = sigma_s^2)")
    if not allow_biased:
        raise SamplerValueError(msg + ". Use var='sde' (the paper's default), or pass "
                                "allow_biased=True if you really want this pairing.")
    warnings.warn(msg, StomaxWarning, stacklevel=4)


# ---------------------------------------------------------------------------- factories

def make_default(*, temperature: float = 1.0) -> Sampler:
    """The model's native rule: Markov mean, posterior variance."""
    return Sampler("default", family.gamma_markov, mean="markov", var="posterior", temperature=temperature)


def make_markov(*, var: str = "sde", temperature: float = 1.0) -> Sampler:
    return Sampler("markov", family.gamma_markov, mean="markov", var=var, temperature=temperature)


def make_ddim(*, var: str = "sde", temperature: float = 1.0) -> Sampler:
    # gamma = sigma_s makes both variance rules exactly 0
    return Sampler("ddim", family.gamma_ddim, mean="ddim", var=var, temperature=temperature)


def make_stomax(*, var: str = "sde", temperature: float = 1.0, allow_biased: bool = False) -> Sampler:
    if var == "posterior":
        _warn_or_refuse_half_variance("stomax", allow_biased)
    return Sampler("stomax", family.gamma_stomax, mean="stomax", var=var, temperature=temperature)


def make_interp(*, p_prime=None, p_double_prime=None, var: str = "sde", temperature: float = 1.0,
                allow_biased: bool = False) -> Sampler:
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
                       temperature=temperature, params={"p_prime": p})
    family.check_unit_interval("p_double_prime", p_double_prime)
    p = float(p_double_prime)
    return Sampler("interp", family.gamma_p_double_prime(p), mean="markov-ddim", var=var,
                   temperature=temperature, params={"p_double_prime": p})


_COMMON = {
    "var": "variance rule: sde (default), posterior, unigem, unigem_accurate",
    "temperature": "factor on the variance (1.0)",
}

BUILTIN_SPECS = [
    SamplerSpec("default", "the model's native rule: Markov mean + posterior variance (DDPM / BFN)",
                make_default, {"temperature": _COMMON["temperature"]}),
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
