"""Shared pieces of the Bayesian-flow-network adapters (GeoBFN, UniGEM's BFN variant).

No upstream code lives here, and nothing here imports an upstream checkout.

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

The t = 0 traps (SPEC 5.3)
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

import contextlib
import math
import warnings
from typing import Callable, Sequence

import torch

from stomax.core import StepState, reverse_step
from stomax.errors import SamplerValueError, StomaxWarning
from stomax.grid import check_snr_increasing
from stomax.noise import molecule_seed
from stomax.samplers import Coefficients, Sampler, make_markov

#: adapter options shared by the BFN adapters (``use(..., options={...})`` / ``--param``)
BFN_OPTIONS = {
    "first_step": "posterior (default): a first step out of sigma_t = 0 whose sampler variance is 0 "
                  "(ddim, sde, unigem) draws from N(mu_s x0_hat, sigma_s^2) instead; family: keep the "
                  "sampler's own first step (ddim then stays at the origin)",
    "clamp_sender": "clamp the coordinate sender sample to +-10 as native does (default: only for "
                    "sampler 'default')",
    "grid": "explicit BFN time grid 0 = t_0 < ... < t_n = 1 (default: uniform, sample_steps steps)",
}

FIRST_STEP_CHOICES = ("posterior", "family")


# ----------------------------------------------------------------------------- schedule

def bfn_gamma(t: float, sigma1: float) -> float:
    """``gamma(t) = 1 - sigma1^(2t)`` in float64 (0 at t = 0, ``1 - sigma1^2`` at t = 1)."""
    return -math.expm1(2.0 * float(t) * math.log(float(sigma1)))


def bfn_schedule(t: float, sigma1: float) -> tuple[float, float]:
    """``(mu_t, sigma_t) = (gamma, sqrt(gamma (1 - gamma)))`` of a continuous BFN variable."""
    g = bfn_gamma(t, sigma1)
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
    g = [float(v) for v in grid]
    if len(g) < 2:
        raise SamplerValueError(f"a BFN time grid needs at least two points, got {g!r}")
    if g[0] != 0.0 or g[-1] != 1.0:
        raise SamplerValueError(f"a BFN time grid runs from 0 (prior) to 1 (data); got {g[0]!r} ... {g[-1]!r}")
    for s1 in sigma1s:
        mus, sigmas = zip(*(bfn_schedule(t, s1) for t in g))
        check_snr_increasing(mus, sigmas, g)
    return g


def eps_from_x0(x_t: torch.Tensor, x0_hat: torch.Tensor, mu_t: float, sigma_t: float) -> torch.Tensor:
    """``eps_hat = (x_t - mu_t x0_hat) / sigma_t``; 0 where ``sigma_t = 0`` (the BFN prior)."""
    if sigma_t <= 0.0:
        return torch.zeros_like(x0_hat)
    return (x_t - mu_t * x0_hat) / sigma_t


def predict_eps_from_x0(x_t, x0_hat, t: float, sigma1: float) -> torch.Tensor:
    mu_t, sigma_t = bfn_schedule(t, sigma1)
    return eps_from_x0(x_t, x0_hat, mu_t, sigma_t)


# ------------------------------------------------------------------------------- noise

class FlatNoise:
    """Noise for a flat ``(n_nodes, D)`` layout with ``segment_ids`` (molecule of each node).

    ``rng="global"``: ``torch.randn`` on the global RNG in the caller's order (upstream order).
    ``rng="per_molecule"``: molecule ``first_index + k`` (the k-th segment) has its own generator
    seeded from ``(seed, index)``; it draws only its own atoms, so a molecule's sample does not
    depend on the batch it is in.
    """

    def __init__(self, sampler: Sampler, segment_ids: torch.Tensor | None, n_nodes: int,
                 first_index: int = 0):
        self.mode = sampler.rng
        self.segment_ids = segment_ids
        self.n_nodes = n_nodes
        self.generators = None
        if self.mode == "per_molecule":
            seg = (segment_ids if segment_ids is not None else torch.zeros(n_nodes, dtype=torch.long)).cpu()
            n_mol = int(seg.max().item()) + 1 if seg.numel() else 0
            self.rows = [torch.nonzero(seg == k).flatten() for k in range(n_mol)]
            self.generators = []
            for k in range(n_mol):
                g = torch.Generator(device="cpu")
                g.manual_seed(molecule_seed(sampler.seed or 0, first_index + k))
                self.generators.append(g)

    def __call__(self, like: torch.Tensor) -> torch.Tensor:
        if self.generators is None:
            return torch.randn(like.shape, dtype=like.dtype, device=like.device)
        out = torch.zeros(like.shape, dtype=like.dtype)
        for g, rows in zip(self.generators, self.rows):
            if len(rows):
                out[rows] = torch.randn((len(rows), *like.shape[1:]), generator=g, dtype=like.dtype)
        return out.to(like.device)


# -------------------------------------------------------------------------------- steps

def first_step_sampler(sampler: Sampler, is_first: bool, mu_t: float, sigma_t: float, mu_s: float,
                       sigma_s: float, policy: str) -> Sampler:
    """The sampler used for a step (the t = 0 trap, see the module docstring): on the first step
    out of the all-zero prior, a sampler whose variance there is 0 is replaced by Markov +
    posterior (``policy="posterior"``), or kept with a warning (``policy="family"``)."""
    if policy not in FIRST_STEP_CHOICES:
        raise SamplerValueError(f"option first_step must be one of {FIRST_STEP_CHOICES}, got {policy!r}")
    if not is_first or sampler.native:
        return sampler
    _, var = sampler.coefficients(mu_t, sigma_t, mu_s, sigma_s)
    if float(var) > 0.0:
        return sampler
    if policy == "posterior":
        return make_markov(var="posterior", temperature=sampler.temperature, rng=sampler.rng,
                           seed=sampler.seed)
    warnings.warn(
        f"sampler {sampler.label()} with first_step='family' adds no noise on the first step out of "
        "the all-zero BFN prior, where an equivariant network predicts x0_hat = 0: the sample "
        "stays at the origin" + (" for every step (DDIM never moves)" if sampler.mean == "ddim" else
                                 " for one step") + ". Use first_step='posterior' (the default).",
        StomaxWarning, stacklevel=3)
    return sampler


def family_update(sampler: Sampler, x_t: torch.Tensor, x0_hat: torch.Tensor, t: float, s: float,
                  mu_t: float, sigma_t: float, mu_s: float, sigma_s: float, z: torch.Tensor,
                  *, project: Callable[[torch.Tensor], torch.Tensor] | None = None,
                  clamp_sender: float | None = None) -> torch.Tensor:
    """One family step of one BFN variable through the ``step`` hook (x0-form).

    ``z`` is the raw standard-normal draw.  ``project`` maps a tensor to the zero-CoM subspace
    (coordinates; ``None`` for charges).  ``clamp_sender``: reproduce the native BFN sender clamp
    -- the sender sample ``y = x0_hat + (sqrt(var) / w) z`` (``w`` the x0 weight of the mean, so
    that ``x_s = (gamma/sigma_t) x_t + w y``) is clamped to ``+-clamp_sender`` and projected,
    and the step is taken with the noise that gives that ``y``.  Without the clamp firing this
    is the same as projecting ``z``.
    """
    eps_hat = eps_from_x0(x_t, x0_hat, mu_t, sigma_t)
    noise = None
    if clamp_sender is not None:
        gamma, var = (float(v) for v in sampler.coefficients(mu_t, sigma_t, mu_s, sigma_s))
        w = mu_s - (gamma * mu_t / sigma_t if sigma_t > 0.0 else 0.0)
        if var > 0.0 and w > 0.0:
            c = math.sqrt(var) / w
            y = torch.clamp(x0_hat + c * z, min=-clamp_sender, max=clamp_sender)
            if project is not None:
                y = project(y)
            noise = (y - x0_hat) / c
    if noise is None:
        noise = project(z) if project is not None else z
    state = StepState(x_t=x_t, node_mask=None, n_com_dims=0, x0_hat=x0_hat, t=t, s=s)
    return reverse_step(state, eps_hat, Coefficients(mu_t, sigma_t, mu_s, sigma_s), noise, sampler)


def resolve_first_step(options: dict) -> str:
    policy = options.get("first_step", "posterior")
    if policy not in FIRST_STEP_CHOICES:
        raise SamplerValueError(f"option first_step must be one of {FIRST_STEP_CHOICES}, got {policy!r}")
    return policy


def warn_if_collapsed(coords: torch.Tensor, sampler: Sampler) -> None:
    """Warn, never silently return every atom at the origin."""
    if coords.numel() > 3 and float(coords.detach().abs().max()) == 0.0:
        warnings.warn(f"sampler {sampler.label()}: every atom of the sample is at the origin "
                      "(a deterministic start from the all-zero BFN prior never moves); use "
                      "first_step='posterior'", StomaxWarning, stacklevel=3)


# ----------------------------------------------------------------- CPU / import stand-ins

def _scatter(src, index, dim=0, out=None, dim_size=None, reduce="sum"):
    """Pure-torch ``torch_scatter.scatter`` (sum / add / mean / max / min / mul)."""
    if dim < 0:
        dim = src.dim() + dim
    if index.dim() != src.dim():
        shape = [1] * src.dim()
        shape[dim] = -1
        index = index.view(shape).expand_as(src)
    if dim_size is None:
        dim_size = int(index.max().item()) + 1 if index.numel() else 0
    size = list(src.shape)
    size[dim] = dim_size
    red = {"add": "sum", "sum": "sum", "mean": "mean", "max": "amax", "min": "amin", "mul": "prod"}[reduce]
    base = torch.zeros(size, dtype=src.dtype, device=src.device) if out is None else out
    return base.scatter_reduce(dim, index, src, reduce=red, include_self=out is not None)


def _scatter_sum(src, index, dim=-1, out=None, dim_size=None):
    return _scatter(src, index, dim, out, dim_size, "sum")


def _scatter_mean(src, index, dim=-1, out=None, dim_size=None):
    return _scatter(src, index, dim, out, dim_size, "mean")


def _scatter_max(src, index, dim=-1, out=None, dim_size=None):
    return _scatter(src, index, dim, out, dim_size, "max"), None


def _scatter_min(src, index, dim=-1, out=None, dim_size=None):
    return _scatter(src, index, dim, out, dim_size, "min"), None


def install_torch_scatter_standin() -> bool:
    """Insert a pure-torch ``torch_scatter`` into ``sys.modules`` if the real one is missing.

    Returns True if the stand-in was installed.  It implements ``scatter``, ``scatter_add``,
    ``scatter_sum``, ``scatter_mean``, ``scatter_max``, ``scatter_min`` (the max/min ``argmax``
    output is ``None``) with ``torch.Tensor.scatter_reduce``: enough for the GeoBFN / UniGEM
    sampling paths.  For training or anything else install the real package:
    ``pip install torch_scatter -f https://data.pyg.org/whl/torch-<version>+<cpu|cuXXX>.html``.
    """
    import importlib.util
    import sys
    import types

    if "torch_scatter" in sys.modules:
        return False
    try:
        if importlib.util.find_spec("torch_scatter") is not None:
            import torch_scatter  # noqa: F401  (the real package imports: nothing to do)
            return False
    except Exception:  # noqa: BLE001 - a broken real install is replaced by the stand-in
        sys.modules.pop("torch_scatter", None)
    import importlib.machinery

    mod = types.ModuleType("torch_scatter")
    mod.__spec__ = importlib.machinery.ModuleSpec("torch_scatter", None)
    mod.__doc__ = "stomax pure-torch stand-in for torch_scatter (sampling only; install the real package)"
    mod.__stomax_standin__ = True
    mod.scatter = _scatter
    mod.scatter_add = _scatter_sum
    mod.scatter_sum = _scatter_sum
    mod.scatter_mean = _scatter_mean
    mod.scatter_max = _scatter_max
    mod.scatter_min = _scatter_min
    sys.modules["torch_scatter"] = mod
    warnings.warn("torch_scatter is not installed: stomax uses a pure-torch stand-in for the "
                  "sampling path (install torch_scatter for training / full speed)", StomaxWarning,
                  stacklevel=2)
    return True


_TORCH_LOAD_WRAPPED = False


def relax_torch_load() -> None:
    """Upstream calls ``torch.load(path)`` on Lightning checkpoints that pickle a config object:
    torch >= 2.6 refuses them (``weights_only=True`` by default) and CUDA tensors fail to load on
    a CPU-only machine.  Inside a patched upstream process, ``torch.load`` defaults to
    ``weights_only=False`` (only load checkpoints you trust) and, without CUDA,
    ``map_location="cpu"``; explicit arguments win."""
    global _TORCH_LOAD_WRAPPED
    if _TORCH_LOAD_WRAPPED:
        return
    original = torch.load

    def load(f, *args, **kwargs):
        kwargs.setdefault("weights_only", False)
        if not torch.cuda.is_available() and len(args) == 0:
            kwargs.setdefault("map_location", "cpu")
        return original(f, *args, **kwargs)

    load.__wrapped__ = original
    torch.load = load
    _TORCH_LOAD_WRAPPED = True


@contextlib.contextmanager
def cuda_linspace_on_cpu():
    """Without CUDA: ``torch.linspace(..., device="cuda...")`` (hard-coded in GeoBFN's
    ``bfn4MolEGNN.__init__`` and UniGEM's ``gaussian_basis``) builds on the CPU for the length of
    the block.  A no-op when CUDA is available."""
    if torch.cuda.is_available() or getattr(torch.linspace, "__stomax_cpu__", False):
        yield
        return
    original = torch.linspace

    def linspace(*args, **kwargs):
        if "device" in kwargs:
            kwargs["device"] = cuda_to_cpu(kwargs["device"])
        return original(*args, **kwargs)

    linspace.__stomax_cpu__ = True
    torch.linspace = linspace
    try:
        yield
    finally:
        torch.linspace = original


def cuda_to_cpu(device):
    """``device`` with any CUDA device replaced by ``"cpu"`` when CUDA is unavailable."""
    if torch.cuda.is_available() or device is None:
        return device
    if isinstance(device, torch.device):
        return torch.device("cpu") if device.type == "cuda" else device
    if isinstance(device, str) and device.startswith("cuda"):
        return "cpu"
    if isinstance(device, int):
        return "cpu"
    return device
