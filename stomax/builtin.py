"""The built-in sampler plugin: the hook implementations of stomax's own samplers -- the family
(:mod:`stomax.samplers`: ``default``, ``markov``, ``ddim``, ``stomax``, ``interp``) and the few-step
solvers (:mod:`stomax.solvers`).  It registers through the entry-point group ``stomax.samplers``
exactly as a third-party sampler package would (``pyproject.toml``: ``samplers =
"stomax.builtin"``); the hook specifications are :mod:`stomax.hookspecs`."""
from __future__ import annotations

from .hookspecs import hookimpl
from .samplers import BUILTIN_SPECS, ChannelSplit, Sampler
from .solvers import SPECS as SOLVER_SPECS
from .solvers import Solver


@hookimpl
def stomax_samplers():
    return [*BUILTIN_SPECS, *SOLVER_SPECS]


@hookimpl(trylast=True)
def step(state, eps_hat, coeffs, noise, sampler, history, denoise):
    """A solver takes its own multistep / multi-call update; any other :class:`Sampler` (or
    :class:`ChannelSplit` of them) steps with its family formula -- unchecked, without a host
    read, in a validated chain."""
    if isinstance(sampler, Solver):
        return sampler.solve(state, eps_hat, coeffs, noise, history, denoise)
    if not isinstance(sampler, (Sampler, ChannelSplit)):
        return None
    return sampler.step_output(state.x_t, eps_hat, coeffs.mu_t, coeffs.sigma_t, coeffs.mu_s,
                               coeffs.sigma_s, noise, x0_hat=state.x0_hat, t=state.t, s=state.s,
                               validate=not (history is not None and history.validated))
