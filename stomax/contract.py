"""The types the three hooks exchange (:mod:`stomax.hookspecs`): what a model adapter returns
(:class:`Prediction`), what a sampler plugin is given (:class:`StepState`, :class:`Coefficients`)
and returns (:class:`StepOutput`), and how a plugin declares a sampler (:class:`SamplerSpec`).
Nothing here computes; the loop is :mod:`stomax.loop`, the math :mod:`stomax.family`."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import torch

__all__ = ["Prediction", "StepState", "Coefficients", "StepOutput", "SamplerSpec"]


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
class Coefficients:
    """Schedule values of one step from ``t`` to the less noisy ``s``."""

    mu_t: Any
    sigma_t: Any
    mu_s: Any
    sigma_s: Any


@dataclass(frozen=True)
class StepOutput:
    """What one reverse step returns (the ``step`` hook): the new sample ``x_s`` and the clean
    prediction ``x0_hat`` it was built from (diffusers' ``prev_sample`` / ``pred_original_sample``)."""

    x_s: torch.Tensor
    x0_hat: torch.Tensor
    #: the state the step actually started from, where the step corrected its input (SA-Solver's
    #: corrector); ``None``: the input itself
    x_t: torch.Tensor | None = None


@dataclass(frozen=True)
class SamplerSpec:
    """What a sampler plugin declares: a name, a one-line summary, its parameters and a factory."""

    name: str
    summary: str
    factory: Callable[..., "Sampler"]
    params: Mapping[str, str] = field(default_factory=dict)  # name -> "description (default)"
