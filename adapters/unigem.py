"""UniGEM adapter (``fengshikun/UniGEM``; a fork of EDM with the same module and class name).

The diffusion variant (``EnVariationalDiffusion.sample`` -> ``sample_p_zs_given_zt``) is
patched exactly like EDM's (see :mod:`stomax_adapters.edm`), with UniGEM's differences:

* with the atom-type head (``--atom_type_pred 1``, or ``--model PAT``) only coordinates are
  diffused: ``sample_p_zs_given_zt`` gets ``z[:, :, :3]`` and returns the coordinates with the
  head's current atom-type prediction appended; the atom types that count come from the final
  t = 0 call ``sample_p_xh_given_z0``, which stays native;
* ``phi`` returns ``(eps, property_pred)`` (or a triple with bond prediction): only eps is used;
* the network switches branch at ``t * 1000 < prediction_threshold_t`` (10): grids stay on the
  1/1000 lattice (``n_steps``), so the switch still happens at the right step;
* extra keyword arguments (``yt``, ``ys``, ``force_t_zero``, ``force_t2_zero``,
  ``pesudo_context``) are accepted; joint property diffusion (``uni_diffusion``) and property
  guidance (``pesudo_context``) are not supported by stomax and raise a clear error.

UniGEM's own ``--optimal_sampling 1`` (mean gamma = 0, its "accurate" polynomial_2 variance)
is ``stomax.sampler("stomax", var="unigem_accurate")`` here; ``var="unigem"`` is its simpler
``2 sigma_t sigma_s``; ``var="sde"`` the paper's exact discrete variance.  Under stomax the
chosen sampler replaces UniGEM's ``optimal_sampling`` flag (``"default"`` is always the native
Markov + posterior rule).

The BFN variant (``sample_bfn``) has no per-step method; its patch points come from
:mod:`stomax_adapters.unigem_bfn` when that module is installed.
"""
from __future__ import annotations

import torch

from stomax.adapter import PatchPoint
from stomax.core import StepState, reverse_step
from stomax.errors import PatchError
from stomax.hookspecs import hookimpl

from . import _upstream
from .edm import N_DIMS, EDMAdapter, _batch_time


class UniGEMAdapter(EDMAdapter):
    name = "unigem"
    summary = ("UniGEM (Feng et al. 2025): EnVariationalDiffusion (EDM fork), diffusion via "
               "sample_p_zs_given_zt; BFN via stomax_adapters.unigem_bfn")
    patch_markers = (
        "class EnVariationalDiffusion",
        "def sample_p_zs_given_zt(self, s, t, zt, node_mask, edge_mask, context, fix_noise=False",
        "def sample_combined_position_feature_noise(self, n_samples, n_nodes, node_mask)",
        "def sample(self, n_samples, n_nodes, node_mask, edge_mask, context, fix_noise=False",
        "for s in reversed(range(0, self.T)):",
        "def sample_bfn(self",
    )
    checkout_markers = ("equivariant_diffusion/en_diffusion.py", "egnn/models.py", "qm9/models.py",
                        "qm9/sampling.py", "configs/datasets_config.py", "eval_analyze.py")

    @property
    def options(self) -> dict:
        """EDM's ``n_steps`` plus the BFN-variant options (``first_step``, ``bfn_flavour``, ...)."""
        from . import unigem_bfn

        return {**EDMAdapter.options, **unigem_bfn.OPTIONS}

    def claims(self, target) -> bool:
        cls = target if isinstance(target, type) else type(target)
        return super(EDMAdapter, self).claims(target) and self._is_fork(cls)

    def verify_checkout(self, path):
        # the base check (markers, incl. "def sample_bfn(") tells UniGEM from EDM
        return super(EDMAdapter, self).verify_checkout(path)

    def prepare_runtime(self) -> None:
        """UniGEM's ``egnn`` imports torch_scatter / torch_sparse / torch_cluster /
        torch_geometric / ase at module level: stub the missing ones (import-only, see
        :func:`stomax_adapters._upstream.install_stubs`)."""
        _upstream.install_stubs()

    def _import(self, checkout):
        self.prepare_runtime()
        return super()._import(checkout)

    # --------------------------------------------------------------- model access
    def coords_only(self, model) -> bool:
        return bool(getattr(getattr(model, "dynamics", None), "mode", None) == "PAT"
                    or getattr(model, "atom_type_pred", False))

    def network_eps(self, model, x_t, t, node_mask, edge_mask, context) -> torch.Tensor:
        out = model.phi(x_t, t, node_mask, edge_mask, context)
        return out[0] if isinstance(out, tuple) else out

    # -------------------------------------------------------------------- the step
    def family_step(self, model, sampler, s, t, zt, node_mask, edge_mask, context, fix_noise=False,
                    **kwargs):
        if getattr(model, "uni_diffusion", False):
            raise PatchError("stomax unigem: joint property diffusion (uni_diffusion) is not supported; "
                             "sample this model unpatched")
        if kwargs.get("pesudo_context") is not None:
            raise PatchError("stomax unigem: property guidance (pesudo_context) is not supported; "
                             "sample this model unpatched")
        self._count(model)
        s, t = self._times(model, s, t)
        coeffs = self._coefficients(model, s, t, zt)
        out = self.network_eps(model, zt, t, node_mask, edge_mask, context)
        coords_only = self.coords_only(model)
        eps = out[:, :, :N_DIMS] if coords_only else out
        # upstream draws through sample_normal -> sample_combined_position_feature_noise, which
        # returns only the coordinate noise in coords-only mode (after drawing h noise too)
        noise = model.sample_combined_position_feature_noise(1 if fix_noise else zt.size(0), zt.size(1),
                                                             node_mask)
        x_t = zt[:, :, :N_DIMS] if coords_only else zt
        state = StepState(x_t, node_mask, N_DIMS, None, model.inflate_batch_array(t, zt),
                          model.inflate_batch_array(s, zt))
        zs = reverse_step(state, eps, coeffs, noise, sampler)
        if coords_only:
            zs = torch.cat([zs, out[:, :, N_DIMS:]], dim=2)
        return zs

    def _build_step(self, native, active):
        adapter = self

        def sample_p_zs_given_zt(self, s, t, zt, node_mask, edge_mask, context, fix_noise=False,
                                 yt=None, ys=None, force_t_zero=False, force_t2_zero=False,
                                 pesudo_context=None, **kwargs):
            if kwargs:
                raise PatchError(f"stomax unigem: unexpected arguments to sample_p_zs_given_zt: "
                                 f"{sorted(kwargs)} (the upstream code changed)")
            return adapter.family_step(self, active().sampler, s, t, zt, node_mask, edge_mask, context,
                                       fix_noise, pesudo_context=pesudo_context)

        sample_p_zs_given_zt.__wrapped__ = native
        return sample_p_zs_given_zt

    def _build_refuse(self, what: str):
        def build(native, active):
            def refuse(self, *args, **kwargs):
                raise PatchError(f"stomax unigem: {what} is not supported under a stomax sampler; "
                                 "sample this model unpatched")

            refuse.__wrapped__ = native
            return refuse

        return build

    def patch_points(self, target) -> list[PatchPoint]:
        points = super().patch_points(target)
        cls = target if isinstance(target, type) else type(target)
        if hasattr(cls, "sample_p_zs_given_zt_annel_lang"):  # sample(annel_l=True): its own step
            points.append(PatchPoint(target, "sample_p_zs_given_zt_annel_lang",
                                     self._build_refuse("annealed Langevin sampling (annel_l)")))
        try:  # the BFN variant's points, owned by stomax_adapters.unigem_bfn
            from . import unigem_bfn
        except ImportError:
            return points
        extra = getattr(unigem_bfn, "patch_points", None)
        if extra is not None:
            points.extend(extra(target))
        return points

    def sample_molecules(self, model, n_samples, sampler, **kwargs):
        info = getattr(model, "_stomax_info", None) or {}
        args = info.get("args")
        if args is not None and getattr(args, "bfn_schedule", False):
            try:
                from . import unigem_bfn
            except ImportError:
                unigem_bfn = None
            fn = getattr(unigem_bfn, "sample_molecules", None)
            if fn is None:
                raise PatchError("this UniGEM model uses the BFN schedule; sampling it needs "
                                 "stomax_adapters.unigem_bfn.sample_molecules")
            return fn(self, model, n_samples, sampler, **kwargs)
        return super().sample_molecules(model, n_samples, sampler, **kwargs)

    def _fix_args(self, args) -> None:
        super()._fix_args(args)
        # what UniGEM's eval_analyze.py fills in for older pickles
        for key, value in (("bfn_schedule", 0), ("bfn_str", 0), ("optimal_sampling", 0),
                           ("freeze_gradient", False)):
            if not hasattr(args, key):
                setattr(args, key, value)


ADAPTER = UniGEMAdapter()


@hookimpl
def stomax_adapters():
    return [ADAPTER]


@hookimpl
def predict_eps(model, x_t, t, context):
    """UniGEM's network (``phi``, first element when it returns a tuple)."""
    if not ADAPTER.claims(model):
        return None
    return ADAPTER.network_eps(model, x_t, _batch_time(t, x_t), context.get("node_mask"),
                               context.get("edge_mask"), context.get("context"))


@hookimpl
def schedule(model, t):
    if not ADAPTER.claims(model):
        return None
    return ADAPTER.schedule_of(model, t)
