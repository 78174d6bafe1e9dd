"""UniGEM adapter (``fengshikun/UniGEM``; a fork of EDM with the same module and class name).

The diffusion variant is patched as EDM's (:mod:`stomax_adapters.edm`); UniGEM's quirks:

* with the atom-type head (``--atom_type_pred 1``, or ``--model PAT``) only coordinates are
  diffused: the chain runs on ``z[:, :, :3]``, the network sees the full ``z`` (coordinates +
  the current atom-type channels, passed in the context), and the step returns the coordinates
  with the head's prediction appended; the atom types that count come from the final t = 0 call
  ``sample_p_xh_given_z0``, which stays native;
* ``phi`` returns ``(eps, property_pred)`` (or a triple with bond prediction): only eps is used;
* the network switches branch at ``t * 1000 < prediction_threshold_t`` (10): grids stay on the
  1/1000 lattice (``n_steps``), so the switch still happens at the right step;
* extra keyword arguments of ``sample_p_zs_given_zt`` (``yt``, ``ys``, ``force_t_zero``,
  ``force_t2_zero``, ``pesudo_context``) are accepted; joint property diffusion
  (``uni_diffusion``), property guidance (``pesudo_context``) and annealed Langevin sampling are
  refused with a clear error;
* importing it needs ``torch_scatter`` / ``torch_geometric`` / ... : stand-ins while loading
  (:func:`stomax_adapters.compat.stand_ins`), and ``gaussian_basis`` builds
  ``torch.linspace(device="cuda:0")`` on every call: on the CPU inside :meth:`runtime`.

UniGEM's own ``--optimal_sampling 1`` (mean gamma = 0, its "accurate" polynomial_2 variance)
is ``stomax.sampler("stomax", var="unigem_accurate")``; ``var="unigem"`` is its simpler
``2 sigma_t sigma_s``.  Under stomax the chosen sampler replaces UniGEM's ``optimal_sampling``
flag (``"default"`` is always the native Markov + posterior rule).

The BFN variant (``sample_bfn``, ``sample_bfn_optimal_sampling``) is in
:mod:`stomax_adapters.unigem_bfn`.
"""
from __future__ import annotations

import contextlib

import torch

from stomax.adapter import PatchPoint
from stomax.errors import PatchError, SamplerValueError
from stomax.loop import Prediction

from stomax import bfn
from stomax import compat
from . import unigem_bfn
from .edm import N_DIMS, EDMAdapter, batch_time


class UniGEMAdapter(EDMAdapter):
    name = "unigem"
    summary = ("UniGEM (Feng et al. 2025): EnVariationalDiffusion (EDM fork), diffusion via "
               "sample_p_zs_given_zt; BFN via sample_bfn")
    patch_markers = EDMAdapter.patch_markers + ("def sample_bfn(self",)
    options = {**EDMAdapter.options, **unigem_bfn.OPTIONS}
    is_fork = True

    def check_options(self, options: dict) -> dict:
        options = bfn.check_options(super().check_options(options))
        if options.get("bfn_flavour", "sample_bfn") not in unigem_bfn.FLAVOURS:
            raise SamplerValueError(f"option bfn_flavour must be one of {unigem_bfn.FLAVOURS}, "
                                    f"got {options['bfn_flavour']!r}")
        return options

    def runtime(self):
        stack = contextlib.ExitStack()
        stack.enter_context(compat.stand_ins())
        stack.enter_context(compat.cuda_on_cpu())
        return stack

    # ------------------------------------------------------------------------ hooks
    def coords_only(self, model) -> bool:
        return bool(getattr(getattr(model, "dynamics", None), "mode", None) == "PAT"
                    or getattr(model, "atom_type_pred", False))

    def predict_eps(self, model, x_t, t, context):
        if getattr(model, "bfn_schedule", False):
            return unigem_bfn.predict(model, x_t, t, context)
        h = context.get("h")
        z = x_t if h is None else torch.cat([x_t, h], dim=2)
        out = model.phi(z, batch_time(t, z), context.get("node_mask"), context.get("edge_mask"),
                        context.get("context"))
        out = out[0] if isinstance(out, tuple) else out
        if h is None:
            return out
        return Prediction(eps=out[:, :, :N_DIMS], aux=out[:, :, N_DIMS:])

    def schedule(self, model, t):
        if getattr(model, "bfn_schedule", False):
            return unigem_bfn.schedule(model, t)
        return super().schedule(model, t)

    # -------------------------------------------------------------------- the step
    def diffused(self, model, zt):
        if not self.coords_only(model):
            return zt, {}
        return zt[:, :, :N_DIMS], {"h": zt[:, :, N_DIMS:]}

    def joined(self, model, x_s, prediction):
        return x_s if prediction.aux is None else torch.cat([x_s, prediction.aux], dim=2)

    def check_step_arguments(self, model, kwargs) -> None:
        unknown = sorted(set(kwargs) - {"yt", "ys", "force_t_zero", "force_t2_zero", "pesudo_context"})
        super().check_step_arguments(model, {k: kwargs[k] for k in unknown})
        if getattr(model, "uni_diffusion", False):
            raise PatchError("stomax unigem: joint property diffusion (uni_diffusion) is not supported; "
                             "sample this model unpatched")
        if kwargs.get("pesudo_context") is not None:
            raise PatchError("stomax unigem: property guidance (pesudo_context) is not supported; "
                             "sample this model unpatched")

    def patch_points(self, target) -> list[PatchPoint]:
        points = super().patch_points(target)
        cls = target if isinstance(target, type) else type(target)
        if hasattr(cls, "sample_p_zs_given_zt_annel_lang"):  # sample(annel_l=True): its own step
            points.append(PatchPoint(target, "sample_p_zs_given_zt_annel_lang", _refuse("annealed Langevin sampling (annel_l)")))
        return points + unigem_bfn.patch_points(self, target)

    # ------------------------------------------------------------------- benchmarking
    def fix_args(self, args) -> None:
        super().fix_args(args)
        # what UniGEM's eval_analyze.py fills in for older pickles
        for key, value in (("bfn_schedule", 0), ("bfn_str", 0), ("optimal_sampling", 0),
                           ("freeze_gradient", False)):
            if not hasattr(args, key):
                setattr(args, key, value)

    def sample_molecules(self, model, n_samples, sampler, **kwargs):
        model = self.loaded(model)
        if getattr(model.args, "bfn_schedule", False):
            kwargs.pop("bucket", None)  # BFN batches are sparse: nothing padded to bucket
            return unigem_bfn.sample_molecules(self, model, n_samples, sampler, **kwargs)
        return super().sample_molecules(model, n_samples, sampler, **kwargs)


def _refuse(what: str):
    def build(native, active):
        def refuse(self, *args, **kwargs):
            raise PatchError(f"stomax unigem: {what} is not supported under a stomax sampler; "
                             "sample this model unpatched")
        return refuse
    return build


ADAPTER = UniGEMAdapter()
