"""The plugin API of stomax: pluggy hook specifications, project name ``stomax``.

Three hooks drive every reverse chain stomax runs -- its own loop (:mod:`stomax.loop`) for the
embedded model, GeoBFN and UniGEM(BFN), and the patched per-step method of EDM / UniGEM:

``predict_eps(model, x_t, t, context)``
    *Adapters.*  Run ``model``'s network on ``x_t`` at model time ``t``; return ``eps_hat`` (a
    tensor shaped like ``x_t``) or, where the upstream predicts the clean sample (the BFNs), a
    :class:`stomax.contract.Prediction` with ``x0`` set.  ``context`` holds what else the network
    needs (masks, edges, conditioning).
``schedule(model, t)``
    *Adapters.*  ``(mu_t, sigma_t)`` of ``model``'s noise schedule at time ``t`` (floats, or
    tensors broadcastable against ``x_t``).
``step(state, eps_hat, coeffs, noise, sampler, history, denoise)``
    *Sampler plugins.*  One reverse step: a :class:`stomax.contract.StepOutput` with ``x_s`` and
    ``x0_hat``.  ``state`` is a :class:`stomax.contract.StepState`, ``coeffs`` a
    :class:`stomax.contract.Coefficients`, ``noise`` a tensor shaped like ``x_t`` (already masked
    and projected) or ``None``.  The loop masks and projects the result.

All three are ``firstresult``: the first non-``None`` answer wins.  An adapter answers only for
the models it claims (:meth:`stomax.adapter.Adapter.claims`; the plugin manager does that check,
adapters write no boilerplate), a sampler plugin only for its own sampler objects.

Declaration hooks: ``stomax_samplers()`` returns :class:`stomax.contract.SamplerSpec` objects,
``stomax_adapters()`` returns :class:`stomax.adapter.Adapter` instances.

Packages register plugins through two entry-point groups, loaded lazily and separately::

    [project.entry-points."stomax.samplers"]
    my_sampler = "my_package.sampler_plugin"      # a module with @hookimpl functions
    [project.entry-points."stomax.adapters"]
    my_model = "my_package.adapter:ADAPTER"        # an Adapter instance (or a module)

After loading, ``check_pending()`` rejects a hook implementation with a misspelt name.
"""
from __future__ import annotations

from typing import Any, Callable

import pluggy
import torch

from .contract import Coefficients, Prediction, SamplerSpec, StepOutput, StepState

PROJECT = "stomax"
#: entry-point groups (separate, so asking for a sampler never imports an adapter)
SAMPLER_GROUP = "stomax.samplers"
ADAPTER_GROUP = "stomax.adapters"

hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)


@hookspec
def stomax_samplers() -> list[SamplerSpec]:
    """Return a list of :class:`stomax.contract.SamplerSpec` this plugin provides."""


@hookspec
def stomax_adapters() -> list[Any]:
    """Return a list of :class:`stomax.adapter.Adapter` instances this plugin provides."""


@hookspec(firstresult=True)
def predict_eps(model: Any, x_t: torch.Tensor, t: float | torch.Tensor,
                context: dict) -> torch.Tensor | Prediction | None:
    """The network's prediction for ``model`` at ``x_t``, model time ``t``; ``None`` if ``model``
    is not yours.  Return ``eps_hat`` (a tensor shaped like ``x_t``), or a
    :class:`stomax.contract.Prediction`.  **A model that predicts the clean sample returns
    ``Prediction(x0=x0_hat)`` here** -- the BFN adapters (GeoBFN, UniGEM's BFN) do, and the loop
    derives ``eps_hat = (x_t - mu_t x0_hat) / sigma_t`` (0 where ``sigma_t = 0``) -- the hook's name
    notwithstanding; ``aux`` carries anything else the network predicted (UniGEM's atom types)."""


@hookspec(firstresult=True)
def schedule(model: Any, t: float | torch.Tensor) -> tuple[Any, Any] | None:
    """``(mu_t, sigma_t)`` of ``model``'s schedule at time ``t`` -- floats, or tensors broadcastable
    against ``x_t`` (per molecule ``(B, 1, 1)``, per channel ``(1, D)``); ``None`` if not yours."""


@hookspec(firstresult=True)
def step(state: StepState, eps_hat: torch.Tensor, coeffs: Coefficients, noise: torch.Tensor | None,
         sampler: Any, history: Any, denoise: Callable[..., torch.Tensor] | None) -> StepOutput | None:
    """A :class:`stomax.contract.StepOutput` (``x_s``, ``x0_hat``); ``None`` if ``sampler`` is
    not yours.  ``history``: the chain's :class:`stomax.loop.ChainState` (``None`` for a step
    called on its own): the step index ``i``, the schedule on the host at every grid point
    (``host``), the earlier steps (``records``: model time, ``lambda``, ``x_t``, ``x0_hat``,
    noise); when ``history.validated`` the loop has checked every step's values and watches
    finiteness, so the step need not read the device.  ``denoise(x, t, coeffs)``: one more
    network call (``predict_eps`` through the hooks, counted in ``history.nfe``) returning the
    clean prediction ``x0_hat`` at ``x``, time ``t`` with schedule values ``coeffs = (mu, sigma)``."""
