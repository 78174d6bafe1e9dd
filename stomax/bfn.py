"""Bayesian flow networks on the sampler family: what the BFN adapters (GeoBFN, UniGEM's BFN
variant) share -- the schedule, grids, and the loop policies of a BFN chain (options
:data:`BFN_OPTIONS`).  No upstream code lives here, and nothing here imports a checkout.

The mapping of a continuous BFN onto the sampler family
-------------------------------------------------------
A continuous BFN variable with accuracy schedule ``rho(t) = sigma1^(-2t)`` (BFN time ``t`` runs
from 0, the prior, to 1, the data) has the input-mean marginal::

    mu(t) | x0  ~  N(gamma(t) x0, gamma(t) (1 - gamma(t))),     gamma(t) = 1 - sigma1^(2t)

so it is a diffusion ``x_t = mu_t x0 + sigma_t eps`` with ``x_t = mu`` (the BFN input mean),
``mu_t = gamma(t)`` and ``sigma_t = sqrt(gamma (1 - gamma))``.  The native Bayesian update
``mu_s = (rho_t mu_t + alpha y) / rho_s`` with sender sample ``y ~ N(x0_hat, 1/alpha)`` and
``alpha = rho_s - rho_t`` is exactly the family's ``markov`` mean with the ``posterior``
variance (``gamma_markov / sigma_t = rho_t / rho_s``, ``sigma_s^2 - gamma_markov^2 = alpha /
rho_s^2``).  The network predicts ``x0_hat`` directly; the family step is taken in x0-form with
``eps_hat = (x_t - mu_t x0_hat) / sigma_t`` (and ``eps_hat = 0`` where ``sigma_t = 0``).

The t = 0 traps
--------------------------
* At ``t = 0``: ``mu_t = sigma_t = 0``.  stomax never divides by ``mu_t`` (x0-form, the
  network's ``x0_hat`` is passed to the core) and takes ``eps_hat = 0`` there, the limit of
  ``gamma_markov eps_hat`` (``gamma_markov = 0`` at ``mu_t = sigma_t = 0``).
* The ``sde`` variance ``2 sigma_t (sigma_s - gamma)`` and UniGEM's ``2 sigma_t sigma_s`` are
  exactly 0 on the first step out of the prior, and ``ddim``'s variance is 0 everywhere.
  Starting from the all-zero prior, an equivariant network predicts ``x0_hat = 0`` (all
  coordinates coincide), so such a first step returns all zeros again, and DDIM then never moves:
  every atom ends at the origin.  stomax's default (option ``first_step="posterior"``) draws
  the first step out of ``sigma_t = 0`` from the exact marginal ``N(mu_s x0_hat, sigma_s^2)``
  (Markov mean, posterior variance -- the native BFN first step) whenever the chosen sampler's
  own variance there is 0; every later step uses the chosen sampler.  ``first_step="family"``
  keeps the sampler's own first step (``ddim`` then warns that the sample collapses to the
  origin).
"""
from __future__ import annotations

import math
import warnings
from typing import Callable, Sequence

import torch

from stomax.errors import SamplerValueError, StomaxWarning
from stomax.grid import check_snr_increasing, check_spacing, resolve_spacing, spaced_times
from stomax.samplers import Coefficients, Sampler, make_markov

#: adapter options shared by the BFN adapters (``use(..., options={...})`` / ``--param``)
BFN_OPTIONS = {
    "first_step": "posterior (default): a first step out of sigma_t = 0 whose sampler variance is 0 "
                  "(ddim, sde, unigem) draws from N(mu_s x0_hat, sigma_s^2) instead; family: keep the "
                  "sampler's own first step (ddim then stays at the origin)",
    "clamp_sender": "clamp the coordinate sender sample to +-10 as native does (default: only for "
                    "sampler 'default')",
    "grid": "explicit BFN time grid 0 = t_0 < ... < t_n = 1 (default: uniform, sample_steps steps)",
    "check_every": "steps between two reads of the chain's finiteness flag (default 50; the last step is "
                   "always checked)",
    "spacing": "how sample_steps steps are spread: uniform, logsnr or karras in the coordinates' lambda = "
               "log(mu/sigma) (the first step out of the prior, lambda = -inf, stays [0, 1/n]); default auto: "
               "the sampler's own (uniform for the family, logsnr for the few-step solvers)",
}

FIRST_STEP_CHOICES = ("posterior", "family")


def check_options(options: dict) -> dict:
    """The values of the BFN options, checked when a patch is made (not at sampling time)."""
    if options.get("first_step", "posterior") not in FIRST_STEP_CHOICES:
        raise SamplerValueError(f"option first_step must be one of {FIRST_STEP_CHOICES}, "
                                f"got {options['first_step']!r}")
    if not isinstance(options.get("clamp_sender", True), bool):
        raise SamplerValueError(f"option clamp_sender must be true or false, got {options['clamp_sender']!r}")
    if options.get("grid") is not None:
        check_bfn_grid(options["grid"], ())
    check_spacing(options.get("spacing"))
    if "check_every" in options:
        from stomax.loop import ChainState
        ChainState(check_every=options["check_every"])  # refuses a bad value in one line
    return options
#: native BFN code clamps input means (and the coordinate sender sample) to +-CLAMP
CLAMP = 10.0


# ----------------------------------------------------------------------------- schedule

def bfn_mu(t: float, sigma1: float) -> float:
    """``mu_t``: the BFN paper's ``gamma(t) = 1 - sigma1^(2t)`` in float64 (0 at t = 0,
    ``1 - sigma1^2`` at t = 1); named ``mu`` here because ``gamma`` is the family's mean
    coefficient."""
    return -math.expm1(2.0 * float(t) * math.log(float(sigma1)))


def bfn_schedule(t: float, sigma1: float) -> tuple[float, float]:
    """``(mu_t, sigma_t) = (gamma, sqrt(gamma (1 - gamma)))`` of a continuous BFN variable."""
    g = bfn_mu(t, sigma1)
    one_minus_g = math.exp(2.0 * float(t) * math.log(float(sigma1)))  # exact, not 1 - g
    return g, math.sqrt(max(g * one_minus_g, 0.0))


def bfn_schedule_float32(t: float, sigma1) -> tuple[float, float]:
    """The schedule as UniGEM's ``sample_bfn_optimal_sampling`` computes it: float32 torch ops
    ``gamma = 1 - sigma1^(2t)``, ``sigma = sqrt(gamma (1 - gamma))``.  Near t = 1, ``1 - gamma``
    (~1e-6 for coordinates) keeps only a few significant bits in float32, so ``sigma`` is off by a
    few per cent from :func:`bfn_schedule`; the optimal-sampling flavour uses these values to
    reproduce the authors' samples."""
    s1 = torch.as_tensor(sigma1, dtype=torch.float32).reshape(-1)[:1].cpu()
    tt = torch.as_tensor([float(t)], dtype=torch.float32)
    g = 1 - torch.pow(s1, 2 * tt)
    sig = torch.sqrt(g * (1 - g))
    return float(g.item()), float(sig.item())


def joint_schedule(parts: Sequence[tuple[int, Callable[[float], tuple[float, float]]]]):
    """A state of several BFN variables side by side (coordinates, then the charge): ``parts``
    is ``[(n_channels, schedule), ...]``; returns ``t -> (mu, sigma)`` as (1, D) float64 tensors,
    one value per channel."""
    def schedule(t):
        mus, sigmas = [], []
        for width, fn in parts:
            mu, sigma = fn(t)
            mus += [mu] * width
            sigmas += [sigma] * width
        return (torch.tensor([mus], dtype=torch.float64), torch.tensor([sigmas], dtype=torch.float64))
    return schedule


def as_float(x) -> float:
    if isinstance(x, torch.Tensor):
        return float(x.detach().reshape(-1)[0].item())
    return float(x)


def uniform_grid(n_steps: int) -> list[float]:
    """BFN times ``[0, 1/n, ..., 1]``, computed as upstream does (``i / n``)."""
    n = int(n_steps)
    if n < 1:
        raise SamplerValueError(f"the number of sample steps must be >= 1, got {n_steps!r}")
    return [i / n for i in range(n + 1)]


def check_bfn_grid(grid: Sequence[float], sigma1s: Sequence[float]) -> list[float]:
    """A BFN grid runs from 0 to 1 with the SNR ``mu/sigma`` strictly increasing (per variable)."""
    try:
        g = [float(v) for v in grid]
    except (TypeError, ValueError):
        raise SamplerValueError(f"option grid must be a list of BFN times, got {grid!r}") from None
    if len(g) < 2:
        raise SamplerValueError(f"a BFN time grid needs at least two points, got {g!r}")
    if g[0] != 0.0 or g[-1] != 1.0:
        raise SamplerValueError(f"a BFN time grid runs from 0 (prior) to 1 (data); got {g[0]!r} ... {g[-1]!r}")
    for s1 in sigma1s:
        mus, sigmas = zip(*(bfn_schedule(t, s1) for t in g))
        check_snr_increasing(mus, sigmas, g)
    return g


def bfn_grid(options: dict, sample_steps: int, sigma1s: Sequence[float], sampler=None) -> list[float]:
    """The grid of a patched BFN loop: option ``grid``, else ``sample_steps`` steps spread by
    option ``spacing`` (uniform; logsnr / karras in the coordinates' lambda after a first
    step ``[0, 1/n]`` out of the prior, where lambda is -inf)."""
    if options.get("grid") is not None:
        return check_bfn_grid(options["grid"], sigma1s)
    spacing = resolve_spacing(options.get("spacing"), sampler)
    if spacing == "uniform" or int(sample_steps) < 2:
        return uniform_grid(sample_steps)
    n, s1 = int(sample_steps), float(sigma1s[0])

    def lam(t):
        mu, sigma = bfn_schedule(t, s1)
        return math.log(mu) - math.log(sigma)
    return check_bfn_grid([0.0] + spaced_times(n - 1, spacing, lam, 1.0 / n, 1.0), sigma1s)


def refuse_edm_variance(sampler: Sampler) -> None:
    if sampler.var == "unigem_accurate":
        raise SamplerValueError(
            "var='unigem_accurate' is UniGEM's polynomial_2 (EDM schedule) approximation and is not "
            "defined for a BFN schedule; for the authors' BFN optimal sampling use "
            "stomax.sampler('stomax', var='unigem')")


# -------------------------------------------------------------------------- policies

def first_step_rule(options: dict) -> Callable[[Sampler, Coefficients], Sampler]:
    """The loop's ``first_step`` policy (the t = 0 trap, see the module docstring): on the first
    step out of the all-zero prior, a sampler whose variance there is 0 on every channel is
    replaced by Markov + posterior (option ``first_step="posterior"``, the default), or kept
    with a warning (``"family"``).  ``default`` is never changed."""
    policy = options.get("first_step", "posterior")
    if policy not in FIRST_STEP_CHOICES:
        raise SamplerValueError(f"option first_step must be one of {FIRST_STEP_CHOICES}, got {policy!r}")

    def rule(sampler: Sampler, c: Coefficients) -> Sampler:
        if sampler.native or not hasattr(sampler, "coefficients"):
            return sampler
        _, var = sampler.coefficients(c.mu_t, c.sigma_t, c.mu_s, c.sigma_s)
        if bool((var > 0.0).any()):
            return sampler
        if policy == "posterior":
            return make_markov(var="posterior", temperature=sampler.temperature)
        warnings.warn(
            f"sampler {sampler.label()} with first_step='family' adds no noise on the first step out of "
            "the all-zero BFN prior, where an equivariant network predicts x0_hat = 0: the sample "
            "stays at the origin" + (" for every step (DDIM never moves)" if sampler.mean == "ddim" else
                                     " for one step") + ". Use first_step='posterior' (the default).",
            StomaxWarning, stacklevel=4)
        return sampler
    return rule


def clamp_sender(project: Callable[[torch.Tensor], torch.Tensor], n_coords: int = 3):
    """The loop's ``shape_noise`` for a BFN state whose first ``n_coords`` channels are
    coordinates: native's clamp of the coordinate sender sample.  The sender sample ``y =
    x0_hat + (sqrt(var) / w) z`` (``w`` the x0 weight of the step's mean, so that ``x_s =
    (gamma / sigma_t) x_t + w y``) is clamped to +-10 and projected, and the step is taken with
    the noise that gives that ``y``; without the clamp firing that is the projected ``z``.
    """
    def shape(z, x0_hat, c: Coefficients, sampler: Sampler):
        zc, rest = z[..., :n_coords], z[..., n_coords:]
        mu_t, sigma_t, mu_s, sigma_s = (float(v.reshape(-1)[0]) if isinstance(v, torch.Tensor) else float(v)
                                        for v in (c.mu_t, c.sigma_t, c.mu_s, c.sigma_s))
        gamma, var = (float(v) for v in sampler.coefficients(mu_t, sigma_t, mu_s, sigma_s))
        w = mu_s - (gamma * mu_t / sigma_t if sigma_t > 0.0 else 0.0)
        if var > 0.0 and w > 0.0:
            x0 = x0_hat[..., :n_coords]
            scale = math.sqrt(var) / w
            y = project(torch.clamp(x0 + scale * zc, min=-CLAMP, max=CLAMP))
            zc = (y - x0) / scale
        else:
            zc = project(zc)
        return torch.cat([zc, rest], dim=-1) if rest.shape[-1] else zc
    return shape


def segment_projection(model, segment_ids: torch.Tensor, n_mol: int):
    """The BFN codebases' ``zero_center_of_mass(x, segment_ids)`` for a flat ``(n_nodes, D)``
    state -- ``scatter_mean`` over each molecule (the one the upstream module imported:
    torch_scatter or stomax's stand-in), that mean subtracted -- with the number of molecules
    given, so a call never reads ``segment_ids.max()`` off the device."""
    import sys

    scatter_mean = getattr(sys.modules.get(type(model).__module__), "scatter_mean", None)
    if scatter_mean is None:  # not the layout this was written for: upstream's own (reads the ids)
        return lambda x: model.zero_center_of_mass(x, segment_ids)

    def project(x):
        return x - scatter_mean(x, segment_ids, dim=0, dim_size=n_mol).index_select(0, segment_ids)
    return project


def project_noise(project: Callable[[torch.Tensor], torch.Tensor], n_coords: int = 3):
    """The loop's ``shape_noise`` without the clamp: project the coordinate channels of ``z``."""
    def shape(z, x0_hat, c, sampler):
        zc, rest = project(z[..., :n_coords]), z[..., n_coords:]
        return torch.cat([zc, rest], dim=-1) if rest.shape[-1] else zc
    return shape


def split_noise(source: Callable[[torch.Tensor], torch.Tensor], widths: Sequence[int]):
    """The loop's ``noise`` for a joint state: one draw per variable, in order (coordinates,
    then charge: the upstream RNG order), joined along the channels."""
    def noise(like: torch.Tensor) -> torch.Tensor:
        parts, at = [], 0
        for w in widths:
            parts.append(source(like[..., at:at + w]))
            at += w
        return torch.cat(parts, dim=-1) if len(parts) > 1 else parts[0]
    return noise


def warn_if_collapsed(coords: torch.Tensor, sampler: Sampler) -> None:
    """Warn, never silently return every atom at the origin."""
    if coords.numel() > 3 and float(coords.detach().abs().max()) == 0.0:
        warnings.warn(f"sampler {sampler.label()}: every atom of the sample is at the origin "
                      "(a deterministic start from the all-zero BFN prior never moves); use "
                      "first_step='posterior'", StomaxWarning, stacklevel=3)
