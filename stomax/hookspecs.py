"""The plugin API of stomax: pluggy hook specifications, project name ``stomax``.

Three hooks drive every reverse chain stomax runs -- its own loop (:mod:`stomax.loop`) for the
embedded model, GeoBFN and UniGEM(BFN), and the patched per-step method of EDM / UniGEM:

``predict_eps(model, x_t, t, context)``
    *Adapters.*  Run ``model``'s network on ``x_t`` at model time ``t``; return ``eps_hat`` (a
    tensor shaped like ``x_t``) or, where the upstream predicts the clean sample, a
    :class:`stomax.loop.Prediction` with ``x0`` set.  ``context`` holds what else the network
    needs (masks, edges, conditioning).
``schedule(model, t)``
    *Adapters.*  ``(mu_t, sigma_t)`` of ``model``'s noise schedule at time ``t`` (floats, or
    tensors broadcastable against ``x_t``).
``step(state, eps_hat, coeffs, noise, sampler, history, denoise)``
    *Sampler plugins.*  One reverse step: a :class:`stomax.samplers.StepOutput` with ``x_s`` and
    ``x0_hat``.  ``state`` is a :class:`stomax.loop.StepState`, ``coeffs`` a
    :class:`stomax.samplers.Coefficients`, ``noise`` a tensor shaped like ``x_t`` (already masked
    and projected) or ``None``.  The loop masks and projects the result.

All three are ``firstresult``: the first non-``None`` answer wins.  An adapter answers only for
the models it claims (:meth:`stomax.adapter.Adapter.claims`; the plugin manager does that check,
adapters write no boilerplate), a sampler plugin only for its own sampler objects.

Declaration hooks: ``stomax_samplers()`` returns :class:`stomax.samplers.SamplerSpec` objects,
``stomax_adapters()`` returns :class:`stomax.adapter.Adapter` instances.

Packages register plugins through two entry-point groups, loaded lazily and separately::

    [project.entry-points."stomax.samplers"]
    my_sampler = "my_package.sampler_plugin"      # a module with @hookimpl functions
    [project.entry-points."stomax.adapters"]
    my_model = "my_package.adapter:ADAPTER"        # an Adapter instance (or a module)

After loading, ``check_pending()`` rejects a hook implementation with a misspelt name.
"""
from __future__ import annotations

import pluggy

PROJECT = "stomax"
#: entry-point groups (separate, so asking for a sampler never imports an adapter)
SAMPLER_GROUP = "stomax.samplers"
ADAPTER_GROUP = "stomax.adapters"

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
    """``eps_hat`` (tensor like ``x_t``) or a :class:`stomax.loop.Prediction` for ``model`` at
    time ``t``; ``None`` if ``model`` is not yours."""


@hookspec(firstresult=True)
def schedule(model, t):
    """``(mu_t, sigma_t)`` of ``model``'s schedule at time ``t``; ``None`` if not yours."""


@hookspec(firstresult=True)
def step(state, eps_hat, coeffs, noise, sampler, history, denoise):
    """A :class:`stomax.samplers.StepOutput` (``x_s``, ``x0_hat``); ``None`` if ``sampler`` is
    not yours.  ``history``: the chain's :class:`stomax.loop.ChainState` (``None`` for a step
    called on its own): the step index ``i``, the schedule on the host at every grid point
    (``host``), the earlier steps (``records``: model time, ``lambda``, ``x_t``, ``x0_hat``,
    noise); when ``history.validated`` the loop has checked every step's values and watches
    finiteness, so the step need not read the device.  ``denoise(x, t, coeffs)``: one more
    network call (``predict_eps`` through the hooks, counted in ``history.nfe``) returning the
    clean prediction ``x0_hat`` at ``x``, time ``t`` with schedule values ``coeffs = (mu, sigma)``."""
