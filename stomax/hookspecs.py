"""Pluggy hook specifications of the project ``stomax``.

Adapters (one per upstream codebase) implement ``predict_eps`` and ``schedule`` for the models
they claim and return ``None`` for any other model; sampler plugins implement ``step`` for the
samplers they made.  All three are ``firstresult`` hooks: the first non-``None`` answer wins, so
a plugin can override a built-in by answering first.  Plugins are found through the entry-point
group ``stomax`` (``[project.entry-points.stomax]`` in a package's ``pyproject.toml``).
"""
from __future__ import annotations

import pluggy

PROJECT = "stomax"
hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)


@hookspec
def stomax_samplers():
    """Return a list of :class:`stomax.samplers.SamplerSpec` this plugin provides."""


@hookspec
def stomax_adapters():
    """Return a list of :class:`stomax.adapter.Adapter` instances this plugin provides."""


@hookspec(firstresult=True)
def predict_eps(model, x_t, t, context):
    """Run ``model``'s network on ``x_t`` at time ``t`` and return ``eps_hat`` (same shape).

    ``context`` is a dict of whatever else the network needs (node and edge masks,
    conditioning).  Return ``None`` if ``model`` is not yours.
    """


@hookspec(firstresult=True)
def schedule(model, t):
    """Return ``(mu_t, sigma_t)`` of ``model``'s noise schedule at time ``t`` (``None``: not yours)."""


@hookspec(firstresult=True)
def step(state, eps_hat, coeffs, noise, sampler):
    """Return ``x_s``, one reverse step of ``sampler`` (``None``: not your sampler).

    ``state`` is a :class:`stomax.core.StepState` (``x_t``, ``x0_hat`` or None, ``node_mask``,
    ``n_com_dims``, ``t``, ``s``), ``coeffs`` a :class:`stomax.samplers.Coefficients`, ``noise``
    a tensor shaped like ``x_t`` (already masked and projected) or ``None``.  Masking and the
    zero-centre-of-mass projection of the result are applied by the caller.
    """
