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
    from .plugins import make_sampler

    return make_sampler(name, **params)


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
