"""EDM adapter (``ehoogeboom/e3_diffusion_for_molecules``, ``EnVariationalDiffusion``).

What is patched (in memory by :func:`stomax.use`, or on disk by ``stomax patch --repo edm``):

* ``sample_p_zs_given_zt`` -- the per-step method ``sample()`` calls for every t > 0.  The
  replacement runs the upstream network (``phi``) and schedule (``gamma``; ``sigma^2 =
  sigmoid(gamma)``, ``alpha^2 = sigmoid(-gamma)``), draws the step noise with the upstream
  ``sample_combined_position_feature_noise`` at the point upstream draws it (so the global
  torch RNG is consumed in the upstream order), and makes the step with the chosen member of
  the family (:func:`stomax.core.reverse_step`: the ``step`` hook, masking, zero centre of
  mass).  Positions and the feature channels ``h`` (one-hot, charges) get the same rule.
* ``sample`` / ``sample_chain`` -- thin wrappers that leave upstream's loop in charge (node
  masks, context conditioning, the final t = 0 decode ``sample_p_xh_given_z0``, the CoM
  check) and only add: the adapter option ``n_steps`` (a K-step grid on the model's 1/T
  lattice, ``stomax.grid.lattice_grid``, so the ``round(t*T)`` table lookup and the network
  see the same t), per-molecule noise for ``rng="per_molecule"``, and the molecule counter.

``sampler="default"`` (Markov mean + posterior variance) is EDM's native rule in closed form;
with the same seed it reproduces native samples up to float round-off (the same random
draws, a different but equivalent arithmetic: see ``tests/test_adapter_edm_integration.py``).
"""
from __future__ import annotations

import os
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from stomax.adapter import Adapter, PatchPoint
from stomax.core import StepState, reverse_step
from stomax.errors import PatchError, SamplerValueError
from stomax.grid import lattice_grid
from stomax.hookspecs import hookimpl
from stomax.noise import PerMoleculeNoise, as_mask
from stomax.samplers import Coefficients

from . import _upstream

N_DIMS = 3


@dataclass
class _Run:
    """One call of a patched ``sample`` / ``sample_chain``."""

    model: Any
    lattice: list[int] | None  # ascending integer timesteps on the native lattice, or None
    T: int  # the model's native number of timesteps
    steps: int = 0  # steps made through the family rule


_LOCAL = threading.local()


def _runs() -> list[_Run]:
    if not hasattr(_LOCAL, "runs"):
        _LOCAL.runs = []
    return _LOCAL.runs


def _current_run(model) -> _Run | None:
    for run in reversed(_runs()):
        if run.model is model:
            return run
    return None


class EDMAdapter(Adapter):
    name = "edm"
    summary = "EDM (Hoogeboom et al. 2022): EnVariationalDiffusion, per-step sample_p_zs_given_zt"
    module = "equivariant_diffusion.en_diffusion"
    module_file = "equivariant_diffusion/en_diffusion.py"
    patch_class = "EnVariationalDiffusion"
    patch_markers = (
        "class EnVariationalDiffusion",
        "def sample_p_zs_given_zt(self, s, t, zt, node_mask, edge_mask, context, fix_noise=False",
        "def sample_combined_position_feature_noise(self, n_samples, n_nodes, node_mask)",
        "def sample(self, n_samples, n_nodes, node_mask, edge_mask, context, fix_noise=False",
        "for s in reversed(range(0, self.T)):",
    )
    checkout_markers = ("equivariant_diffusion/en_diffusion.py", "egnn/models.py", "qm9/models.py",
                        "qm9/sampling.py", "configs/datasets_config.py", "eval_analyze.py")
    #: a method only the UniGEM fork has (same module and class name as EDM)
    fork_marker = "sample_bfn"
    options = {
        "n_steps": "number of reverse steps K on the model's 1/T lattice (default T; K dividing T "
                   "gives the exact strided grid)",
    }

    # ------------------------------------------------------------------ recognising
    def _is_fork(self, cls) -> bool:
        return hasattr(cls, self.fork_marker)

    def claims(self, target) -> bool:
        cls = target if isinstance(target, type) else type(target)
        return super().claims(target) and not self._is_fork(cls)

    def default_target(self):
        for modname, mod in list(sys.modules.items()):
            if mod is None or not (modname == self.module or modname.endswith("." + self.module)):
                continue
            cls = getattr(mod, self.patch_class, None)
            if isinstance(cls, type) and self.claims(cls):
                return cls
        raise PatchError(f"adapter {self.name!r}: no {self.patch_class} of {self.name} is imported "
                         f"({self.module}); import it first or pass the class or a model instance")

    def verify_checkout(self, path: Path) -> Path:
        root = super().verify_checkout(path)
        src = (root / self.module_file).read_text(encoding="utf-8", errors="replace")
        if f"def {self.fork_marker}(" in src:
            raise PatchError(f"{root} is a UniGEM checkout (its {self.patch_class} has "
                             f"{self.fork_marker}); use --repo unigem")
        return root

    # --------------------------------------------------------------- model access
    @staticmethod
    def schedule_of(model, t) -> tuple[torch.Tensor, torch.Tensor]:
        """``(mu_t, sigma_t)`` = ``(alpha_t, sigma_t)`` of the upstream ``gamma`` at model time
        ``t`` in [0, 1] (a float or a (B, 1) tensor), shaped like ``t`` (B, 1)."""
        if not isinstance(t, torch.Tensor):
            t = torch.full((1, 1), float(t))
        if t.dim() < 2:
            t = t.reshape(-1, 1)
        g = model.gamma(t)
        return torch.sqrt(torch.sigmoid(-g)), torch.sqrt(torch.sigmoid(g))

    def network_eps(self, model, x_t, t, node_mask, edge_mask, context) -> torch.Tensor:
        """The network's eps prediction for all channels of ``x_t`` (EDM: ``phi``)."""
        return model.phi(x_t, t, node_mask, edge_mask, context)

    def coords_only(self, model) -> bool:
        """True when only coordinates are diffused (UniGEM's atom-type head)."""
        return False

    # -------------------------------------------------------------------- the step
    @staticmethod
    def _count(model) -> None:
        run = _current_run(model)
        if run is not None:
            run.steps += 1

    def _times(self, model, s, t):
        """Remap (s, t) of a patched ``sample`` loop running with ``model.T = K`` onto the
        native lattice points of the K-step grid."""
        run = _current_run(model)
        if run is None or run.lattice is None:
            return s, t
        K = len(run.lattice) - 1
        lat = torch.tensor(run.lattice, device=s.device)
        i = torch.round(s * K).long().clamp(0, K - 1)
        return lat[i] / run.T, lat[i + 1] / run.T

    def _coefficients(self, model, s, t, like):
        gamma_s = model.gamma(s)
        gamma_t = model.gamma(t)
        sigma_s = model.sigma(gamma_s, target_tensor=like)
        sigma_t = model.sigma(gamma_t, target_tensor=like)
        mu_s = model.alpha(gamma_s, target_tensor=like)
        mu_t = model.alpha(gamma_t, target_tensor=like)
        return Coefficients(mu_t, sigma_t, mu_s, sigma_s)

    def family_step(self, model, sampler, s, t, zt, node_mask, edge_mask, context, fix_noise=False):
        """One reverse step ``zt -> zs`` with ``sampler`` (EDM: all channels)."""
        self._count(model)
        s, t = self._times(model, s, t)
        coeffs = self._coefficients(model, s, t, zt)
        eps = self.network_eps(model, zt, t, node_mask, edge_mask, context)
        noise = model.sample_combined_position_feature_noise(1 if fix_noise else zt.size(0), zt.size(1),
                                                             node_mask)
        state = StepState(zt, node_mask, N_DIMS, None, model.inflate_batch_array(t, zt),
                          model.inflate_batch_array(s, zt))
        return reverse_step(state, eps, coeffs, noise, sampler)

    # -------------------------------------------------------------------- patching
    def _build_step(self, native, active):
        adapter = self

        def sample_p_zs_given_zt(self, s, t, zt, node_mask, edge_mask, context, fix_noise=False, **kwargs):
            if kwargs:
                raise PatchError(f"stomax {adapter.name}: unexpected arguments to sample_p_zs_given_zt: "
                                 f"{sorted(kwargs)}")
            return adapter.family_step(self, active().sampler, s, t, zt, node_mask, edge_mask, context,
                                       fix_noise)

        sample_p_zs_given_zt.__wrapped__ = native
        return sample_p_zs_given_zt

    def _per_molecule_noise(self, model, source: PerMoleculeNoise, coords_only: bool):
        in_nf = int(model.in_node_nf)

        def sample_combined_position_feature_noise(n_samples, n_nodes, node_mask):
            if n_samples != len(source.generators):
                raise SamplerValueError("rng='per_molecule' cannot be combined with fix_noise=True "
                                        "(one noise draw broadcast over the batch); use rng='global'")
            width = N_DIMS if coords_only else N_DIMS + in_nf
            dtype = node_mask.dtype if node_mask.is_floating_point() else torch.get_default_dtype()
            like = torch.empty((n_samples, n_nodes, width), dtype=dtype, device=node_mask.device)
            z = source(like, node_mask, N_DIMS)
            m = as_mask(node_mask, z)
            return z * m if m is not None else z

        return sample_combined_position_feature_noise

    def _build_sample(self, native, active):
        adapter = self

        def sample(self, n_samples, n_nodes, node_mask, *args, **kwargs):
            ap = active()
            T = int(self.T)
            n_steps = ap.options.get("n_steps")
            lattice = None
            if n_steps is not None and int(n_steps) != T:
                lattice = list(reversed(lattice_grid(T, int(n_steps))))
            sampler = ap.sampler
            override = None
            if sampler.rng == "per_molecule":
                first = ap.molecules_seen
                source = PerMoleculeNoise(sampler.seed, range(first, first + int(n_samples)))
                override = adapter._per_molecule_noise(self, source, adapter.coords_only(self))
            run = _Run(self, lattice, T)
            _runs().append(run)
            had_override = "sample_combined_position_feature_noise" in vars(self)
            try:
                if lattice is not None:
                    self.T = len(lattice) - 1
                if override is not None:
                    self.sample_combined_position_feature_noise = override
                out = native(self, n_samples, n_nodes, node_mask, *args, **kwargs)
            finally:
                self.T = T
                if override is not None and not had_override:
                    del self.sample_combined_position_feature_noise
                _runs().remove(run)
            ap.molecules_seen += int(n_samples)
            if os.environ.get("STOMAX_VERBOSE"):
                print(f"stomax: {adapter.name} sampled {int(n_samples)} molecules, {run.steps} steps with "
                      f"{sampler.label()}" + (f" on a {len(lattice) - 1}-step lattice grid" if lattice else ""),
                      file=sys.stderr)
            return out

        sample.__wrapped__ = native
        return sample

    def patch_points(self, target) -> list[PatchPoint]:
        cls = target if isinstance(target, type) else type(target)
        for attr in ("sample_p_zs_given_zt", "sample", "phi", "sample_combined_position_feature_noise"):
            if not hasattr(cls, attr) and not hasattr(target, attr):
                raise PatchError(f"{cls.__name__} has no {attr!r}: the upstream {self.name} code changed "
                                 "and this adapter cannot patch it")
        points = [PatchPoint(target, "sample_p_zs_given_zt", self._build_step),
                  PatchPoint(target, "sample", self._build_sample)]
        if hasattr(cls, "sample_chain"):
            points.append(PatchPoint(target, "sample_chain", self._build_sample))
        return points

    # ------------------------------------------------------------------- benchmarking
    def _import(self, checkout):
        return _upstream.import_checkout(checkout, ["qm9.models", "qm9.sampling", "configs.datasets_config"])

    def _fix_args(self, args) -> None:
        # what eval_analyze.py does to old pickles
        if not hasattr(args, "normalization_factor"):
            args.normalization_factor = 1
        if not hasattr(args, "aggregation_method"):
            args.aggregation_method = "sum"

    def load_model(self, model_path=None, checkout=None, device: str = "cpu"):
        """Build the model with the checkout's own ``qm9.models.get_model`` from
        ``MODEL_PATH/args.pickle`` and load ``generative_model_ema.npy`` (or
        ``generative_model.npy`` when ``args.ema_decay == 0``), as ``eval_analyze.py`` does.
        ``model_path`` may also name one checkpoint file in that directory (UniGEM's
        ``--checkpoint_epoch``: ``generative_model_ema_2000.npy``)."""
        import os
        import pickle

        if model_path is None:
            raise SamplerValueError(f"adapter {self.name!r} needs the upstream model directory "
                                    "(args.pickle + generative_model_ema.npy)")
        checkout = checkout or os.environ.get(f"STOMAX_{self.name.upper()}_REPO")
        if checkout is None:
            raise SamplerValueError(f"adapter {self.name!r} needs the upstream checkout "
                                    f"(pass checkout= or set STOMAX_{self.name.upper()}_REPO)")
        self.prepare_runtime()
        qm9_models, qm9_sampling, datasets_config = self._import(checkout)
        model_path = Path(model_path).expanduser()
        weights = None
        if model_path.is_file():  # a specific checkpoint, e.g. UniGEM's generative_model_ema_2000.npy
            weights, model_path = model_path, model_path.parent
        with open(model_path / "args.pickle", "rb") as fh:
            args = pickle.load(fh)
        self._fix_args(args)
        args.cuda = str(device).startswith("cuda")
        args.device = torch.device(device)
        dataset_info = datasets_config.get_dataset_info(args.dataset, args.remove_h)
        model, nodes_dist, prop_dist = qm9_models.get_model(args, args.device, dataset_info, None)
        fn = "generative_model_ema.npy" if getattr(args, "ema_decay", 0) > 0 else "generative_model.npy"
        if weights is not None:
            fn = weights.name
        state = torch.load(model_path / fn, map_location=args.device)
        model.load_state_dict(state)
        model.to(args.device)
        model.eval()
        model._stomax_info = {"args": args, "dataset_info": dataset_info, "nodes_dist": nodes_dist,
                              "prop_dist": prop_dist, "sample_fn": qm9_sampling.sample,
                              "checkpoint": model_path / fn, "checkout": Path(checkout).resolve(),
                              "device": args.device}
        return model

    def _node_counts(self, nodes_dist, n: int, sampler, seed: int, first: int) -> torch.Tensor:
        if sampler.rng == "per_molecule":
            from stomax.noise import molecule_seed

            out = []
            for i in range(first, first + n):
                g = torch.Generator().manual_seed(molecule_seed(seed, i) ^ 0x5EED)
                out.append(int(nodes_dist.n_nodes[torch.multinomial(nodes_dist.prob, 1, generator=g)]))
            return torch.tensor(out)
        return nodes_dist.sample(n)

    def sample_molecules(self, model, n_samples: int, sampler, *, n_steps: int | None = None,
                         seed: int = 0, first_index: int = 0, batch_size: int = 100,
                         progress=None) -> dict:
        import numpy as np

        import stomax

        info = getattr(model, "_stomax_info", None)
        if info is None:
            raise SamplerValueError(f"adapter {self.name!r}: load the model with load_model() first")
        if isinstance(sampler, str):
            sampler = stomax.sampler(sampler)
        args, dataset_info = info["args"], info["dataset_info"]
        if len(getattr(args, "conditioning", []) or []) > 0:
            raise SamplerValueError("conditional EDM models are not supported by sample_molecules")
        if sampler.rng == "global":
            torch.manual_seed(seed)
        pos, types, masks, charges = [], [], [], []
        options = {"n_steps": n_steps} if n_steps is not None else {}
        done = 0
        with stomax.use(model, sampler, options=options) as active:
            active.molecules_seen = first_index
            while done < n_samples:
                bs = min(batch_size, n_samples - done)
                nodes = self._node_counts(info["nodes_dist"], bs, sampler, seed, first_index + done)
                out = info["sample_fn"](args, info["device"], model, dataset_info,
                                        prop_dist=info["prop_dist"], nodesxsample=nodes)
                one_hot, charge, x, node_mask = out[:4]
                if isinstance(x, list):  # UniGEM with bond prediction
                    x = x[0]
                pos.append(x.detach().cpu().float().numpy())
                types.append(torch.argmax(one_hot, dim=2).cpu().numpy().astype(np.int64))
                masks.append(node_mask.squeeze(-1).cpu().numpy() > 0.5)
                if getattr(args, "include_charges", False) and charge.numel():
                    charges.append(charge.squeeze(-1).cpu().numpy().astype(np.int64))
                done += bs
                if progress is not None:
                    progress(done)
        result = {"positions": np.concatenate(pos).astype(np.float32),
                  "atom_types": np.concatenate(types),
                  "node_mask": np.concatenate(masks)}
        if charges:
            result["charges"] = np.concatenate(charges)
        return result

    def describe_model(self, model) -> dict:
        info = getattr(model, "_stomax_info", None) or {}
        args = info.get("args")
        return {
            "adapter": self.name,
            "checkpoint": str(info.get("checkpoint")) if info.get("checkpoint") else None,
            "checkpoint_sha256": _upstream.sha256_file(info["checkpoint"]) if info.get("checkpoint") else None,
            "upstream_commit": _upstream.git_commit(info["checkout"]) if info.get("checkout") else None,
            "dataset": getattr(args, "dataset", None),
            "timesteps": int(getattr(model, "T", 0)) or None,
            "noise_schedule": getattr(args, "diffusion_noise_schedule", None),
            "include_charges": bool(getattr(args, "include_charges", False)),
        }


ADAPTER = EDMAdapter()


@hookimpl
def stomax_adapters():
    return [ADAPTER]


@hookimpl
def predict_eps(model, x_t, t, context):
    """EDM's network on ``x_t`` at model time ``t``; ``context``: ``node_mask``, ``edge_mask``,
    ``context`` (conditioning, optional)."""
    if not ADAPTER.claims(model):
        return None
    return ADAPTER.network_eps(model, x_t, _batch_time(t, x_t), context.get("node_mask"),
                               context.get("edge_mask"), context.get("context"))


def _batch_time(t, x_t) -> torch.Tensor:
    """Model time ``t`` (float or tensor) as the (B, 1) tensor EDM's network takes."""
    if not isinstance(t, torch.Tensor) or t.numel() == 1:
        return torch.full((x_t.size(0), 1), float(t), dtype=x_t.dtype, device=x_t.device)
    return t.reshape(x_t.size(0), 1)


@hookimpl
def schedule(model, t):
    if not ADAPTER.claims(model):
        return None
    return ADAPTER.schedule_of(model, t)
