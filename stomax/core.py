"""One reverse step through the hooks, and a generic reverse loop built from them.

Adapters that patch an upstream per-step method call :func:`reverse_step`; models with no
loop of their own (the embedded default) use :func:`sample_loop`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Sequence

import torch

from .errors import NonFiniteError
from .family import all_finite
from .noise import as_mask, remove_mean
from .plugins import get_plugin_manager
from .samplers import Coefficients, Sampler


@dataclass
class StepState:
    """What a ``step`` hook sees of the current sample."""

    x_t: torch.Tensor
    node_mask: torch.Tensor | None = None  # (B, N) or (B, N, 1); None: no padding
    n_com_dims: int = 3  # leading channels kept at zero centre of mass (positions)
    x0_hat: torch.Tensor | None = None  # set when the model predicts x0 directly
    t: Any = None
    s: Any = None


def reverse_step(state: StepState, eps_hat: torch.Tensor, coeffs: Coefficients,
                 noise: torch.Tensor | None, sampler: Sampler) -> torch.Tensor:
    """``x_s`` from the first plugin that answers the ``step`` hook, then masked and projected."""
    x_s = get_plugin_manager().hook.step(state=state, eps_hat=eps_hat, coeffs=coeffs,
                                         noise=noise, sampler=sampler)
    if x_s is None:
        raise NonFiniteError(f"no plugin implements a step for sampler {sampler!r}")
    m = as_mask(state.node_mask, x_s)
    if m is not None:
        x_s = x_s * m
    if state.n_com_dims:
        x_s = remove_mean(x_s, state.node_mask, state.n_com_dims)
    if not all_finite(x_s):
        raise NonFiniteError(f"sampler {sampler.label()} produced a non-finite x_s at t={state.t!r}")
    return x_s


def sample_loop(model, x_T: torch.Tensor, grid: Sequence, sampler: Sampler,
                noise: Callable[..., torch.Tensor], *, node_mask=None, context=None,
                n_com_dims: int = 3, progress: Callable[[int], None] | None = None) -> torch.Tensor:
    """Run ``sampler`` over ``grid`` (descending times, ending at the last point) using the
    ``predict_eps`` and ``schedule`` hooks of whichever adapter claims ``model``.

    Returns the sample at the last grid point (no t = 0 decode: that is the model's own).
    """
    hook = get_plugin_manager().hook
    ctx = dict(context or {})
    ctx.setdefault("node_mask", node_mask)
    x = x_T
    for i, (t, s) in enumerate(zip(grid[:-1], grid[1:])):
        eps_hat = hook.predict_eps(model=model, x_t=x, t=t, context=ctx)
        if eps_hat is None:
            raise NonFiniteError(f"no adapter answers predict_eps for {type(model).__name__}")
        mu_t, sigma_t = hook.schedule(model=model, t=t)
        mu_s, sigma_s = hook.schedule(model=model, t=s)
        z = noise(x, node_mask, n_com_dims)
        x = reverse_step(StepState(x, node_mask, n_com_dims, None, t, s), eps_hat,
                         Coefficients(mu_t, sigma_t, mu_s, sigma_s), z, sampler)
        if progress is not None:
            progress(i)
    return x
