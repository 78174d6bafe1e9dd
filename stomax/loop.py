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

The device.  A chain never reads a device value on the host while it runs: :func:`sample`
evaluates the schedule at every grid point first, validates every step of the grid at once
(:func:`validate`: one read per chain, before the first network call) and places the
coefficients on the state's device once; inside the chain, finiteness is a device flag
(:class:`ChainState`) read every ``check_every`` steps and at the end.  The messages are worked
out only when something failed.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import torch

from .errors import AdapterError, NonFiniteError, SamplerValueError
from .family import all_finite, finite_flag
from .noise import as_mask, remove_mean
from .plugins import hooks
from .contract import Coefficients, Prediction, StepOutput, StepState
from .samplers import Sampler

__all__ = ["Prediction", "StepState", "Chain", "ChainState", "Record", "StepInfo", "masked_projection",
           "step", "sample", "validate", "eps_from_x0", "to_host", "CHECK_EVERY", "KEEP_RECORDS"]

#: steps a chain remembers for multistep solvers (SA-Solver's order 3 needs 2 earlier ones)
KEEP_RECORDS = 3

#: default number of steps between two reads of a chain's finiteness flag
CHECK_EVERY = 50


@dataclass(frozen=True)
class StepInfo:
    """Handed to :func:`sample`'s ``callback`` after every step."""

    i: int
    t: Any
    s: Any
    prediction: Prediction
    output: StepOutput
    x: torch.Tensor  # the new state (``output.x_s`` after ``chain.project``)


@dataclass(frozen=True)
class Record:
    """One step a chain took, as a multistep solver needs it: the model time ``t``, its schedule
    values on the host ``(mu, sigma)``, the state the step started from, its ``x0_hat`` and the
    noise it drew."""

    t: Any
    host: tuple | None
    x_t: torch.Tensor
    x0_hat: torch.Tensor | None
    noise: torch.Tensor | None


class ChainState:
    """What the loop keeps for one reverse chain (one per :func:`sample` run; for a patched
    EDM / UniGEM, one per upstream ``sample()`` call): the grid and its schedule values on the
    host, the step index, the number of network calls, whether the grid was validated, the last
    few steps (:class:`Record`, for multistep solvers) and the finiteness flags -- 0-dim device
    tensors, read only by :meth:`check`.

    ``check_every``: steps between two reads of the flags (a diverged chain stops early); the
    last step is always checked.
    """

    def __init__(self, grid: Sequence | None = None, *, check_every: int = CHECK_EVERY):
        if isinstance(check_every, bool) or not isinstance(check_every, int) or check_every < 1:
            raise SamplerValueError(f"check_every must be a whole number of steps >= 1, got {check_every!r}")
        self.grid = list(grid) if grid is not None else None
        self.check_every = check_every
        self.i = 0            # steps taken
        self.nfe = 0          # network calls made through the loop
        self.validated = False
        self.host = None      # (mu, sigma) at every grid point, on the host (floats or CPU tensors)
        self.records: list[Record] = []  # the last few steps (newest last), for multistep solvers
        self._bad = None      # any non-finite eps_hat or x_s so far (device bool: True = wrong)
        self._eps_bad = None  # any non-finite eps_hat so far
        self._n_ok = None     # steps taken before the first non-finite one (device int64)

    def watch(self, eps: torch.Tensor, x_s: torch.Tensor) -> None:
        """Fold one step's finiteness into the flags (device ops only)."""
        eps_bad = ~finite_flag(eps)
        bad = eps_bad | ~finite_flag(x_s)
        if self._bad is None:
            self._bad, self._eps_bad, self._n_ok = bad, eps_bad, (~bad).long()
        else:
            self._bad = self._bad | bad
            self._eps_bad = self._eps_bad | eps_bad
            self._n_ok = self._n_ok + (~self._bad).long()

    def due(self) -> bool:
        """Whether the flags are read after the step just taken (every ``check_every``, the last)."""
        last = self.grid is not None and self.i >= len(self.grid) - 1
        return last or self.i % self.check_every == 0

    def check(self, x: torch.Tensor, sampler=None) -> None:
        """Read the flags (one host read); raise :class:`NonFiniteError` naming the first step
        that went non-finite (model time) and the molecules of ``x`` that are non-finite."""
        if self._bad is None or not bool(self._bad):
            return
        k = int(self._n_ok)
        t = self.grid[k] if self.grid is not None and k < len(self.grid) else None
        label = sampler.label() if hasattr(sampler, "label") else repr(sampler)
        what = ("eps_hat contains a non-finite value: the network output is broken"
                if bool(self._eps_bad) else f"sampler {label} produced a non-finite x_s")
        raise NonFiniteError(_diverged(f"{what} (first at step {k + 1})", t, x))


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


def _prediction(chain: Chain, x_t: torch.Tensor, t, state: ChainState | None = None) -> Prediction:
    out = hooks().predict_eps(model=chain.model, x_t=x_t, t=t, context=chain.context)
    if out is None:
        raise AdapterError(f"no adapter answers predict_eps() for {type(chain.model).__name__}; "
                           "`stomax adapters` lists the loaded ones")
    if state is not None:
        state.nfe += 1
    return out if isinstance(out, Prediction) else Prediction(eps=out)


def _on(c: tuple, like: torch.Tensor) -> tuple:
    """Schedule values placed for arithmetic with ``like``: host tensors with dimensions go to
    ``like``'s device (0-dim tensors and floats mix with any device as they are)."""
    return tuple(v.to(like.device, non_blocking=True)
                 if isinstance(v, torch.Tensor) and v.dim() and v.device != like.device else v for v in c)


def to_host(values: Sequence[tuple]) -> list[tuple]:
    """Schedule values (one ``(mu, sigma)`` per grid point) with every device tensor copied to
    the host in one go: one-element tensors become floats, others float64 CPU tensors."""
    dev = [v for pair in values for v in pair if isinstance(v, torch.Tensor) and v.device.type != "cpu"]
    flat = iter(torch.cat([v.detach().reshape(-1).double() for v in dev]).cpu().tolist()) if dev else None

    def host(v):
        if not isinstance(v, torch.Tensor):
            return float(v)
        if v.device.type != "cpu":
            vals = [next(flat) for _ in range(v.numel())]
            return vals[0] if v.numel() == 1 else torch.tensor(vals, dtype=torch.float64).reshape(v.shape)
        return float(v) if v.numel() == 1 else v.detach().double()
    return [tuple(host(v) for v in pair) for pair in values]


def _denoiser(chain: Chain, state: ChainState | None):
    """``denoise(x, t, coeffs)`` for the ``step`` hook: one more network call through the hooks
    (counted), returning ``x0_hat`` at ``x`` (``coeffs``: ``(mu, sigma)`` at ``t``)."""
    def denoise(x: torch.Tensor, t, coeffs: tuple) -> torch.Tensor:
        if chain.before_step is not None:
            x = chain.before_step(x)
        pred = _prediction(chain, x, t, state)
        if pred.x0 is not None:
            return pred.x0
        mu, sigma = coeffs
        return (x - sigma * pred.eps) / mu
    return denoise


def validate(chain: Chain, grid: Sequence, at: Sequence[tuple], first_sampler=None) -> bool:
    """Check every step of ``grid`` (schedule values ``at``, one ``(mu, sigma)`` per point) for
    ``chain.sampler`` -- finite, non-negative values, an SNR that increases, a legal gamma and
    variance -- with one host read per device; on a failure the step's own check raises with its
    message.  Returns ``False`` (nothing checked) for a sampler without ``validate`` (a plugin
    sampler checks its own steps).  ``first_sampler``: the sampler of the first step if the
    chain's ``first_step`` policy changed it."""
    samplers = [first_sampler or chain.sampler] + [chain.sampler] * (len(grid) - 2)
    if not all(hasattr(smp, "validate") for smp in samplers):
        return False
    flags: list = []
    for smp, t, s, c_t, c_s in zip(samplers, grid[:-1], grid[1:], at[:-1], at[1:]):
        smp.validate(*c_t, *c_s, t=t, s=s, flags=flags)
    by_device: dict = {}
    for f in flags:
        by_device.setdefault(f.device, []).append(f)
    if any(bool(torch.stack(fs).any()) for fs in by_device.values()):
        for smp, t, s, c_t, c_s in zip(samplers, grid[:-1], grid[1:], at[:-1], at[1:]):
            smp.validate(*c_t, *c_s, t=t, s=s)  # raises the step's own message
        raise SamplerValueError("the schedule of this chain failed a check that no single step reproduces")
    return True


def step(chain: Chain, x_t: torch.Tensor, t, s, *, at_t: tuple | None = None, at_s: tuple | None = None,
         sampler: Sampler | None = None, state: ChainState | None = None,
         host: tuple | None = None) -> tuple[torch.Tensor, Prediction, StepOutput]:
    """One reverse step ``t -> s``; returns ``(x_s, prediction, step output)``.  ``at_t`` /
    ``at_s``: the schedule values if already known (the loop reuses ``s`` as the next ``t``).

    ``state``: the chain's :class:`ChainState`.  With a state nothing here reads the device:
    finiteness goes into the state's flags (read when :meth:`ChainState.due`), and a validated
    state tells the built-in samplers to skip their value checks.  Without one, the step checks
    its values and finiteness at once (a single step called on its own).
    ``host``: the step's :class:`Coefficients` on the host, for ``chain.shape_noise`` (default:
    the ones used)."""
    if chain.before_step is not None:
        x_t = chain.before_step(x_t)
    pred = _prediction(chain, x_t, t, state)
    mu_t, sigma_t = chain.coefficients_at(t) if at_t is None else at_t
    mu_s, sigma_s = chain.coefficients_at(s) if at_s is None else at_s
    coeffs = Coefficients(mu_t, sigma_t, mu_s, sigma_s)
    sampler = chain.sampler if sampler is None else sampler
    eps = pred.eps if pred.eps is not None else eps_from_x0(x_t, pred.x0, mu_t, sigma_t)
    z = chain.noise(x_t)
    if chain.shape_noise is not None:
        z = chain.shape_noise(z, pred.x0, host or coeffs, sampler)
    try:
        out = hooks().step(state=StepState(x_t, pred.x0, t, s), eps_hat=eps, coeffs=coeffs, noise=z,
                           sampler=sampler, history=state, denoise=_denoiser(chain, state))
    except NonFiniteError as exc:
        raise NonFiniteError(_diverged(str(exc), t, eps if not all_finite(eps) else x_t)) from None
    if out is None:
        raise AdapterError(f"no sampler plugin implements a step for {sampler!r}")
    x_s = chain.project(out.x_s) if chain.project is not None else out.x_s
    if state is None:
        if not all_finite(x_s):
            raise NonFiniteError(_diverged(f"sampler {sampler.label()} produced a non-finite x_s", t, x_s))
        return x_s, pred, out
    state.watch(eps, x_s)
    host_t = state.host[state.i] if state.host is not None and state.i < len(state.host) else None
    state.records = state.records[-(KEEP_RECORDS - 1):] + [
        Record(t, host_t, out.x_t if out.x_t is not None else x_t, out.x0_hat, z)]
    state.i += 1
    if state.due():
        state.check(x_s, sampler)
    return x_s, pred, out


def _diverged(what: str, t, x: torch.Tensor) -> str:
    """One message for a chain that went non-finite: where (model time), which molecules (rows
    of the batch), and how to tell a broken model from a sampler problem."""
    where = ""
    if t is not None:
        tt = float(t.reshape(-1)[0]) if isinstance(t, torch.Tensor) else float(t)
        where = f" at model time t={tt:.4g}"
    rows = ""
    if x.dim() >= 3:
        bad = torch.nonzero((~torch.isfinite(x)).flatten(1).any(1)).flatten().tolist()
        rows = f"; molecules {bad[:10]}{' ...' if len(bad) > 10 else ''} of this batch of {x.shape[0]}"
    return (f"{what}{where}{rows}. If sampler 'default' (the native rule) diverges "
            "too, the model itself does: untrained or broken weights (a random network does this)")


def sample(chain: Chain, x: torch.Tensor, grid: Sequence, *,
           callback: Callable[[StepInfo], None] | None = None,
           state: ChainState | None = None) -> torch.Tensor:
    """Run ``chain`` over ``grid`` (model times, most noisy first) from ``x``; returns the
    sample at the last grid point (the model's own final decode is the caller's).

    The schedule is evaluated at every grid point, the grid validated and the values placed on
    ``x``'s device before the first network call; no step reads the device (see
    :class:`ChainState`, whose ``nfe`` counts the network calls; pass ``state`` to read it)."""
    grid = list(grid)
    state = ChainState(grid) if state is None else state
    state.grid = grid
    values = [chain.coefficients_at(t) for t in grid]
    # schedule and times on the host: one read where they live on the device
    copied = to_host([(*c, t) for c, t in zip(values, grid)])
    host = state.host = [c[:2] for c in copied]
    first = None
    if chain.first_step is not None and len(grid) > 1:
        first = chain.first_step(chain.sampler, Coefficients(*host[0], *host[1]))
    # validated on the host copies (no device read)
    state.validated = validate(chain, [c[2] for c in copied], host, first)
    at = [_on(c, x) for c in values]
    for i, (t, s) in enumerate(zip(grid[:-1], grid[1:])):
        sampler = first if i == 0 and first is not None else chain.sampler
        x, pred, out = step(chain, x, t, s, at_t=at[i], at_s=at[i + 1], sampler=sampler, state=state,
                            host=Coefficients(*host[i], *host[i + 1]))
        if callback is not None:
            callback(StepInfo(i, t, s, pred, out, x))
    return x  # (the last step read the flags: ChainState.due)
