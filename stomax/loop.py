"""The reverse chain: one step and one loop, driven by the three hooks.

Every chain stomax drives runs through :func:`step` -- the embedded model, GeoBFN and UniGEM(BFN)
through :func:`sample`, and the patched per-step method of EDM / UniGEM one step at a time.  A
step is::

    x_t   <- chain.before_step(x_t)                       (adapter policy, e.g. GeoBFN's +-10 clamp)
    pred   = predict_eps(model, x_t, t, context)          (hook: eps_hat, or a Prediction with x0)
    coeffs = schedule(model, t), schedule(model, s)       (hook)
    z      = chain.noise(x_t)                             (the noise source: global RNG or per molecule)
    z      = chain.shape_noise(z, x0_hat, coeffs, sampler)   (adapter policy, e.g. GeoBFN's sender clamp)
    out    = step(state, eps_hat, coeffs, z, sampler)     (hook: StepOutput(x_s, x0_hat))
    x_s    = chain.project(out.x_s)                       (mask + zero centre of mass)

Adapter-specific policy enters only through the :class:`Chain` fields; the loop has no branch
on any upstream.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import torch

from .errors import AdapterError, NonFiniteError
from .family import all_finite
from .noise import as_mask, remove_mean
from .plugins import hooks
from .samplers import Coefficients, Sampler, StepOutput

__all__ = ["Prediction", "StepState", "Chain", "StepInfo", "masked_projection", "step", "sample",
           "eps_from_x0"]


@dataclass(frozen=True)
class Prediction:
    """What ``predict_eps`` returns where a bare ``eps_hat`` tensor is not enough: the clean
    prediction ``x0`` (BFNs predict it; ``eps`` is then derived), and ``aux`` -- anything else
    the network predicted that the caller keeps (UniGEM's atom-type head)."""

    eps: torch.Tensor | None = None
    x0: torch.Tensor | None = None
    aux: Any = None


@dataclass(frozen=True)
class StepState:
    """What a ``step`` hook sees of the current sample (``t``, ``s``: model times)."""

    x_t: torch.Tensor
    x0_hat: torch.Tensor | None = None
    t: Any = None
    s: Any = None


@dataclass(frozen=True)
class StepInfo:
    """Handed to :func:`sample`'s ``callback`` after every step."""

    i: int
    t: Any
    s: Any
    prediction: Prediction
    output: StepOutput
    x: torch.Tensor  # the new state (``output.x_s`` after ``chain.project``)


def masked_projection(node_mask: torch.Tensor | None, n_com_dims: int = 3) -> Callable[[torch.Tensor], torch.Tensor]:
    """The usual ``project``: zero the padding atoms and move the first ``n_com_dims``
    channels (positions) to zero centre of mass over the real atoms."""
    def project(x: torch.Tensor) -> torch.Tensor:
        m = as_mask(node_mask, x)
        if m is not None:
            x = x * m
        return remove_mean(x, node_mask, n_com_dims) if n_com_dims else x
    return project


def eps_from_x0(x_t: torch.Tensor, x0_hat: torch.Tensor, mu_t, sigma_t) -> torch.Tensor:
    """``eps_hat = (x_t - mu_t x0_hat) / sigma_t``, 0 where ``sigma_t = 0`` (a BFN prior).
    Coefficient tensors are used in ``x_t``'s dtype."""
    if isinstance(sigma_t, torch.Tensor):
        mu_t, sigma_t = (v.to(x_t.dtype) if v.dim() else v for v in (mu_t, sigma_t))
        safe = torch.where(sigma_t == 0, torch.ones_like(sigma_t), sigma_t)
        return torch.where(sigma_t == 0, torch.zeros_like(x0_hat), (x_t - mu_t * x0_hat) / safe)
    if sigma_t <= 0.0:
        return torch.zeros_like(x0_hat)
    return (x_t - mu_t * x0_hat) / sigma_t


@dataclass
class Chain:
    """How one reverse chain of ``model`` runs: the sampler, the noise source and the
    adapter's policies, all explicit.

    ``noise(like) -> z``: a standard normal draw shaped like ``like`` (masked and projected by
    the source where that is its convention).  ``context``: what ``predict_eps`` needs besides
    ``x_t``.  ``project(x_s)``: applied to every step's result (default: nothing).
    ``before_step(x_t)``: applied before the network call (GeoBFN's clamp of the input means).
    ``shape_noise(z, x0_hat, coeffs, sampler)``: turns the raw draw into the step's noise
    (GeoBFN: projection and native's sender clamp).  ``first_step(sampler, coeffs)``: the
    sampler of the first step of a :func:`sample` run (BFNs: out of the all-zero prior).
    ``schedule(t)``: overrides the ``schedule`` hook (UniGEM's own float32 conventions).
    """

    model: Any
    sampler: Sampler
    noise: Callable[[torch.Tensor], torch.Tensor]
    context: dict = field(default_factory=dict)
    project: Callable[[torch.Tensor], torch.Tensor] | None = None
    before_step: Callable[[torch.Tensor], torch.Tensor] | None = None
    shape_noise: Callable[..., torch.Tensor] | None = None
    first_step: Callable[[Sampler, Coefficients], Sampler] | None = None
    schedule: Callable[[Any], tuple] | None = None

    def coefficients_at(self, t) -> tuple:
        if self.schedule is not None:
            return self.schedule(t)
        out = hooks().schedule(model=self.model, t=t)
        if out is None:
            raise AdapterError(f"no adapter answers schedule() for {type(self.model).__name__}; "
                               "`stomax adapters` lists the loaded ones")
        return out


def _prediction(chain: Chain, x_t: torch.Tensor, t) -> Prediction:
    out = hooks().predict_eps(model=chain.model, x_t=x_t, t=t, context=chain.context)
    if out is None:
        raise AdapterError(f"no adapter answers predict_eps() for {type(chain.model).__name__}; "
                           "`stomax adapters` lists the loaded ones")
    return out if isinstance(out, Prediction) else Prediction(eps=out)


def step(chain: Chain, x_t: torch.Tensor, t, s, *, at_t: tuple | None = None, at_s: tuple | None = None,
         sampler: Sampler | None = None) -> tuple[torch.Tensor, Prediction, StepOutput]:
    """One reverse step ``t -> s``; returns ``(x_s, prediction, step output)``.  ``at_t`` /
    ``at_s``: the schedule values if already known (the loop reuses ``s`` as the next ``t``)."""
    if chain.before_step is not None:
        x_t = chain.before_step(x_t)
    pred = _prediction(chain, x_t, t)
    mu_t, sigma_t = chain.coefficients_at(t) if at_t is None else at_t
    mu_s, sigma_s = chain.coefficients_at(s) if at_s is None else at_s
    coeffs = Coefficients(mu_t, sigma_t, mu_s, sigma_s)
    sampler = chain.sampler if sampler is None else sampler
    eps = pred.eps if pred.eps is not None else eps_from_x0(x_t, pred.x0, mu_t, sigma_t)
    z = chain.noise(x_t)
    if chain.shape_noise is not None:
        z = chain.shape_noise(z, pred.x0, coeffs, sampler)
    try:
        out = hooks().step(state=StepState(x_t, pred.x0, t, s), eps_hat=eps, coeffs=coeffs, noise=z,
                           sampler=sampler)
    except NonFiniteError as exc:
        raise NonFiniteError(_diverged(str(exc), t, eps if not all_finite(eps) else x_t)) from None
    if out is None:
        raise AdapterError(f"no sampler plugin implements a step for {sampler!r}")
    x_s = chain.project(out.x_s) if chain.project is not None else out.x_s
    if not all_finite(x_s):
        raise NonFiniteError(_diverged(f"sampler {sampler.label()} produced a non-finite x_s", t, x_s))
    return x_s, pred, out


def _diverged(what: str, t, x: torch.Tensor) -> str:
    """One message for a chain that went non-finite: where (model time), which molecules (rows
    of the batch), and how to tell a broken model from a sampler problem."""
    tt = float(t.reshape(-1)[0]) if isinstance(t, torch.Tensor) else float(t)
    rows = ""
    if x.dim() >= 3:
        bad = torch.nonzero((~torch.isfinite(x)).flatten(1).any(1)).flatten().tolist()
        rows = f"; molecules {bad[:10]}{' ...' if len(bad) > 10 else ''} of this batch of {x.shape[0]}"
    return (f"{what} at model time t={tt:.4g}{rows}. If sampler 'default' (the native rule) diverges "
            "too, the model itself does: untrained or broken weights (a random network does this)")


def sample(chain: Chain, x: torch.Tensor, grid: Sequence, *,
           callback: Callable[[StepInfo], None] | None = None) -> torch.Tensor:
    """Run ``chain`` over ``grid`` (model times, most noisy first) from ``x``; returns the
    sample at the last grid point (the model's own final decode is the caller's)."""
    at_s = chain.coefficients_at(grid[0])
    for i, (t, s) in enumerate(zip(grid[:-1], grid[1:])):
        at_t, at_s = at_s, chain.coefficients_at(s)
        sampler = chain.sampler
        if i == 0 and chain.first_step is not None:
            sampler = chain.first_step(sampler, Coefficients(*at_t, *at_s))
        x, pred, out = step(chain, x, t, s, at_t=at_t, at_s=at_s, sampler=sampler)
        if callback is not None:
            callback(StepInfo(i, t, s, pred, out, x))
    return x
