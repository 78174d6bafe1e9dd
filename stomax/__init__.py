"""stomax: the DDPM / DDIM / StoMax sampler family for trained 3D molecule generators.

>>> import stomax
>>> s = stomax.sampler("stomax")                      # gamma = 0, SDE variance
>>> x_s = s.step(x_t, eps_hat, mu_t, sigma_t, mu_s, sigma_s, noise)   # doctest: +SKIP
>>> with stomax.use(model, "stomax"):                 # doctest: +SKIP
...     molecules = model.sample(...)                 # upstream code, StoMax steps
"""
from __future__ import annotations

__version__ = "0.1.0"

from .errors import (AdapterError, NonFiniteError, PatchError, SamplerValueError, StomaxError,
                     StomaxWarning, UnknownSamplerError)
from .samplers import Coefficients, Sampler, SamplerSpec, StepOutput


def sampler(name: str = "stomax", /, **params) -> Sampler:
    """A sampler of the family by name: ``"default"`` (the model's native rule), ``"markov"``,
    ``"ddim"``, ``"stomax"``, ``"interp"`` (``p_prime=`` or ``p_double_prime=``) or any name a
    plugin registers.  Common parameters: ``var=`` ("sde", "posterior", "unigem",
    "unigem_accurate"), ``temperature=``.  The noise source is not the sampler's: pass
    ``rng=`` / ``seed=`` to :func:`use` or to an adapter's ``sample_molecules``.
    """
    from .plugins import sampler_specs

    if not isinstance(name, str):
        raise UnknownSamplerError(f"a sampler name must be a string, got {type(name).__name__} {name!r}")
    specs = sampler_specs()
    if name not in specs:
        raise UnknownSamplerError(f"unknown sampler {name!r}; known samplers: {', '.join(sorted(specs))}")
    spec = specs[name]
    moved = sorted({"rng", "seed"} & set(params))
    if moved:
        raise SamplerValueError(f"{', '.join(moved)} belong(s) to the noise source, not the sampler: pass "
                                "them to stomax.use(model, sampler, rng=..., seed=...) or to "
                                "sample_molecules(..., rng=..., seed=...)")
    unknown = sorted(set(params) - set(spec.params)) if spec.params else []
    if unknown:
        from .params import did_you_mean

        raise SamplerValueError(f"sampler {name!r} takes no parameter {', '.join(unknown)}"
                                f"{did_you_mean(unknown, spec.params)}; its parameters are: {', '.join(spec.params)}")
    return spec.factory(**params)


def use(target, sampler="stomax", /, **params):
    """Context manager: ``target``'s own sampling code uses ``sampler`` inside the block; the
    original is restored on exit (also on an exception).  Keywords: sampler parameters,
    ``rng=`` ("global": upstream RNG order, or "per_molecule"), ``seed=``, ``options={...}``
    (adapter options).  See :func:`stomax.patching.use`."""
    from .patching import use as _use

    return _use(target, sampler, **params)


__all__ = ["sampler", "use", "Sampler", "SamplerSpec", "Coefficients", "StepOutput", "StomaxError",
           "SamplerValueError", "UnknownSamplerError", "AdapterError", "PatchError",
           "NonFiniteError", "StomaxWarning", "__version__"]
