"""stomax adapter for GeoBFN (AlgoMole/GeoBFN, ``core/model/bfn/bfn_base.py``).

What is patched
---------------
GeoBFN's whole sampling loop is ``bfn4MolEGNN.forward(n_nodes, edge_index, sample_steps=None,
edge_attr=None, segment_ids=None)``; the network is ``interdependency_modeling``.  The patch
replaces ``forward`` with the same signature and the same return value (the list of
``(coords, charge)`` x0-predictions, one per step plus the final t = 1 call) and leaves the rest
native: the prior (all zeros), the network calls (at ``max(t, t_min)``, as upstream), the +-10
clamp and zero-CoM projection of the input means at the top of every step, the nearest-bin-centre
charge decode and the final t = 1 call.  Without CUDA, the hard-coded ``cuda`` devices of
``bfn4MolEGNN.__init__`` are mapped to the CPU while a patch is active (see CPU below).

The mapping (x0-form)
---------------------
BFN time runs 0 -> 1 (noise decreases).  For each continuous BFN variable with accuracy
``sigma1`` (coordinates: ``model.sigma1_coord``, 0.001 in the configs; the scalar charge
variable: ``model.sigma1_charges``, 0.15): ``x_t`` = the BFN input mean ``mu``,
``mu_t = gamma(t) = 1 - sigma1^(2t)``, ``sigma_t = sqrt(mu_t (1 - mu_t))``.  The network predicts
``x0_hat`` (coordinates: ``coord_pred``; charge: with ``charge_discretised_loss`` the nearest of
the ``bins`` bin centres to the predicted expectation, as upstream does, else the continuous
prediction) and the adapter passes it to the core with ``eps_hat = (x_t - mu_t x0_hat) /
sigma_t`` (0 where ``sigma_t = 0``).  Each step ``t_{i-1} -> t_i`` takes its coefficients at the
grid times themselves (``t_0 = 0``: ``mu_t = sigma_t = 0``, the BFN prior with accuracy 1),
exactly like upstream's Bayesian update, while the network sees ``max(t, t_min)``.

Native = ``markov`` mean + ``posterior`` variance exactly (upstream's Bayesian update).
``stomax.sampler("default")`` reproduces it, including the clamp of the coordinate sender
sample ``y = x0_hat + N(0, 1/alpha)`` to +-10 (``clamp_sender``; it fires often at 1000 steps)
and upstream's RNG order (per step: coordinate noise ``(n_nodes, 3)`` then charge noise
``(n_nodes, 1)``, from the global torch RNG).  The rule applies to coordinates and charges alike.

The t = 0 traps (SPEC 5.3)
--------------------------
* ``mu_t = sigma_t = 0`` at t = 0: no division by ``mu_t`` anywhere (x0-form); ``eps_hat = 0``
  and ``gamma_markov = 0`` there.
* The first ``sde`` step adds no noise: ``2 sigma_t (sigma_s - gamma) = 0`` at ``sigma_t = 0``
  (same for UniGEM's ``2 sigma_t sigma_s``), and ``ddim`` never adds noise.  From the all-zero
  prior an equivariant network predicts ``x0_hat = 0``, so that step returns all zeros; with
  ``ddim`` the chain never moves and every atom would end at the origin.  What stomax does: with
  the default option ``first_step="posterior"``, the first step out of ``sigma_t = 0`` is drawn
  from the exact marginal ``N(mu_s x0_hat, sigma_s^2)`` (the native first step: Markov mean,
  posterior variance, times the sampler's temperature) whenever the chosen sampler's own
  variance there is 0; all later steps use the chosen sampler.  ``first_step="family"`` keeps
  the sampler's own first step; stomax then warns (``StomaxWarning``), and warns again if the
  sample ends with every atom at the origin.  ``default`` / ``markov`` + ``posterior`` are never
  changed (their first step already has variance ``sigma_s^2``).

Options (``stomax.use(model, "stomax", options={...})`` or ``--param K=V``)
-------------------------------------------------------------------------
``first_step`` (``"posterior"`` | ``"family"``), ``clamp_sender`` (bool, default: True only for
``default``), ``grid`` (explicit BFN times ``0 = t_0 < ... < t_n = 1``, checked for strictly
increasing SNR; default ``i / sample_steps``).  Any step count works.

CPU and dependencies (the upstream files stay untouched)
--------------------------------------------------------
* ``torch_scatter`` (needed by ``bfn_base.py``) has no PyPI wheels and often fails to build:
  if it is missing, :meth:`GeoBFNAdapter.prepare_runtime` puts a pure-torch stand-in
  (``scatter``/``scatter_mean``/... with ``Tensor.scatter_reduce``) into ``sys.modules``.  For
  training install the real one: ``pip install torch_scatter -f
  https://data.pyg.org/whl/torch-<torch version>+cpu.html`` (or ``+cu121`` etc.).
  :func:`import_bfn_base` (used by ``load_model`` and the tests) also stands in, import-only,
  for ``torchdiffeq``, ``absl`` and ``torch_geometric`` when they are missing (``bfn_base``
  imports them but the sampling path does not use them); GeoBFN's own scripts need the real
  ``torch_geometric``, ``pytorch_lightning``, ``absl-py``, ``torchdiffeq``, ``wandb``...
* hard-coded CUDA: ``bfn4MolEGNN.__init__`` defaults to ``device="cuda"`` and builds
  ``torch.linspace(..., device="cuda:0")``.  Without CUDA, while a stomax patch is active
  (``stomax patch/run`` activate it as soon as ``bfn_base`` is imported) ``__init__`` runs with
  ``device="cpu"`` and that ``linspace`` on the CPU; :func:`build_model` does the same.
* ``torch.load`` (GeoBFN's ``RecoverCallback`` calls ``torch.load(ckpt_path)`` on Lightning
  checkpoints, which pickle the config, and its ``QM9`` dataset loads pickled ``Data``): in a
  patched process it defaults to ``weights_only=False`` (trusted files only) and, without CUDA,
  ``map_location="cpu"``.
* ``geobfn_train.py --test`` ends in ``core/evaluation/visualization.py``, which uses
  ``Axes3D.w_xaxis`` (removed in matplotlib 3.8): aliased to ``xaxis`` when missing.
* When these run: ``stomax run --repo geobfn`` loads this plugin before GeoBFN's ``bfn_base``
  is imported and runs :meth:`GeoBFNAdapter.prepare_runtime` then, so a missing
  ``torch_scatter`` is stood in.  ``stomax patch`` appends its hook line at the end of
  ``bfn_base.py``, after ``from torch_scatter import scatter_mean``: on a machine without
  torch_scatter use ``stomax run`` (or install torch_scatter).  The ``cuda`` devices and
  ``torch.load`` are handled in both modes (they are used after the import).

Running GeoBFN's own evaluation on CPU (random-weight or trained checkpoint; from a directory
holding ``dataset/qm9/{train,valid,test}.npz`` -- e.g. ``stomax data qm9 --out dataset/qm9`` --
and ``logs/${LOGNAME}_geobfn/<exp>/checkpoints/last.ckpt``)::

    stomax run --repo geobfn --sampler stomax -- \
        python GEOBFN/geobfn_train.py --config_file GEOBFN/configs/bfn4molgen.yaml \
        --test --no_wandb --exp_name <exp> --sample_steps 50 --eval_data_num 1000
"""
from __future__ import annotations

import hashlib
import importlib
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import torch

from stomax.adapter import Adapter, PatchPoint
from stomax.errors import AdapterError, SamplerValueError
from stomax.hookspecs import hookimpl

from . import _bfn_common as bfn
from ._upstream import missing_module

__all__ = ["GeoBFNAdapter", "ADAPTER", "geobfn_forward", "import_bfn_base", "build_model",
           "cpu_construction"]

MODULE = "core.model.bfn.bfn_base"
MODULE_FILE = "core/model/bfn/bfn_base.py"
CLASS = "bfn4MolEGNN"
QM9_ATOM_DECODER = ("H", "C", "N", "O", "F")


# ------------------------------------------------------------------ the patched forward

def _charge_x0(model, k_hat: torch.Tensor) -> torch.Tensor:
    """The charge variable's x0_hat: the bin centre nearest to the predicted expectation
    (``charge_discretised_loss``), else the continuous prediction -- as upstream does."""
    if not model.charge_discretised_loss:
        return k_hat
    k_c = model.K_c.unsqueeze(-1).unsqueeze(0)
    e_k_hat = (k_hat * k_c).sum(dim=1, keepdim=True)
    return model.K_c[(e_k_hat - k_c).abs().argmin(dim=1)]


def _grid(model, sample_steps, options) -> list[float]:
    sigma1s = (bfn.as_float(model.sigma1_coord), bfn.as_float(model.sigma1_charges))
    if options.get("grid") is not None:
        return bfn.check_bfn_grid(options["grid"], sigma1s)
    steps = model.sample_steps if sample_steps is None else sample_steps
    return bfn.uniform_grid(steps)


def geobfn_forward(model, active, n_nodes, edge_index, sample_steps=None, edge_attr=None,
                   segment_ids=None):
    """``bfn4MolEGNN.forward`` with each Bayesian update replaced by ``active.sampler``'s step."""
    sampler = active.sampler
    options = active.options
    if sampler.var == "unigem_accurate":
        raise SamplerValueError("var='unigem_accurate' is UniGEM's polynomial_2 (EDM schedule) "
                                "approximation and is not defined for GeoBFN's BFN schedule")
    device = model.device
    if segment_ids is None:
        segment_ids = torch.zeros(n_nodes, dtype=torch.long, device=device)
    grid = _grid(model, sample_steps, options)
    first_step = bfn.resolve_first_step(options)
    clamp = options.get("clamp_sender", sampler.native)
    clamp_sender = 10.0 if clamp else None
    s1_coord = bfn.as_float(model.sigma1_coord)
    s1_charge = bfn.as_float(model.sigma1_charges)
    n_mol = int(segment_ids.max().item()) + 1 if n_nodes else 0
    noise = bfn.FlatNoise(sampler, segment_ids, n_nodes, first_index=active.molecules_seen)

    def project(x):
        return model.zero_center_of_mass(x, segment_ids)

    mu_pos_t = torch.zeros((n_nodes, 3)).to(device)
    mu_charge_t = torch.zeros((n_nodes, 1)).to(device)
    theta_traj = []
    for t, s in zip(grid[:-1], grid[1:]):
        t_net = torch.ones((n_nodes, 1)).to(device) * t
        t_net = torch.clamp(t_net, min=model.t_min)
        gamma_coord = 1 - torch.pow(model.sigma1_coord, 2 * t_net)
        gamma_charge = 1 - torch.pow(model.sigma1_charges, 2 * t_net)
        mu_charge_t = torch.clamp(mu_charge_t, min=-10, max=10)
        mu_pos_t = torch.clamp(mu_pos_t, min=-10, max=10)
        mu_pos_t = project(mu_pos_t)
        coord_pred, k_hat = model.interdependency_modeling(
            time=t_net, mu_charge_t=mu_charge_t, mu_pos_t=mu_pos_t, gamma_coord=gamma_coord,
            gamma_charge=gamma_charge, edge_index=edge_index, edge_attr=edge_attr,
            segment_ids=segment_ids, inference=True)
        charge_x0 = _charge_x0(model, k_hat)

        # coordinates (noise drawn first, as upstream)
        c = (*bfn.bfn_schedule(t, s1_coord), *bfn.bfn_schedule(s, s1_coord))
        step_sampler = bfn.first_step_sampler(sampler, t == grid[0], *c, first_step)
        z = noise(coord_pred)
        mu_pos_t = bfn.family_update(step_sampler, mu_pos_t, coord_pred, t, s, *c, z,
                                     project=project, clamp_sender=clamp_sender)
        # charges
        h = (*bfn.bfn_schedule(t, s1_charge), *bfn.bfn_schedule(s, s1_charge))
        step_sampler = bfn.first_step_sampler(sampler, t == grid[0], *h, first_step)
        z = noise(charge_x0)
        mu_charge_t = bfn.family_update(step_sampler, mu_charge_t, charge_x0, t, s, *h, z)
        theta_traj.append((coord_pred, charge_x0))

    mu_charge_t = torch.clamp(mu_charge_t, min=-10, max=10)
    mu_pos_t = torch.clamp(mu_pos_t, min=-10, max=10)
    mu_pos_final, k_hat_final = model.interdependency_modeling(
        time=torch.ones((n_nodes, 1)).to(device), mu_charge_t=mu_charge_t, mu_pos_t=mu_pos_t,
        gamma_coord=1 - model.sigma1_coord ** 2, gamma_charge=1 - model.sigma1_charges ** 2,
        edge_index=edge_index, edge_attr=edge_attr, segment_ids=segment_ids)
    theta_traj.append((mu_pos_final, _charge_x0(model, k_hat_final)))
    bfn.warn_if_collapsed(mu_pos_t, sampler)
    active.molecules_seen += n_mol
    return theta_traj


# ------------------------------------------------------------------ CPU construction

def cpu_construction():
    """While constructing a ``bfn4MolEGNN`` without CUDA: ``torch.linspace(device="cuda:0")``
    builds on the CPU.  A no-op when CUDA is available."""
    return bfn.cuda_linspace_on_cpu()


def _cpu_init(native):
    def __init__(self, *args, **kwargs):
        if torch.cuda.is_available():
            return native(self, *args, **kwargs)
        # positional device is the 3rd parameter (in_node_nf, hidden_nf, device, ...)
        if len(args) >= 3:
            args = list(args)
            args[2] = bfn.cuda_to_cpu(args[2])
        else:
            kwargs["device"] = bfn.cuda_to_cpu(kwargs.get("device", "cuda"))
        with cpu_construction():
            return native(self, *args, **kwargs)
    return __init__


def build_model(cls, *args, **kwargs):
    """Construct ``cls`` (``bfn4MolEGNN``) so that it also works without CUDA: a ``device``
    of ``cuda`` (the upstream default) becomes ``cpu`` and the hard-coded ``cuda:0`` linspace is
    built on the CPU.  With CUDA available this is plain ``cls(*args, **kwargs)``."""
    obj = cls.__new__(cls)
    _cpu_init(lambda self, *a, **k: cls.__init__(self, *a, **k))(obj, *args, **kwargs)
    return obj


_construct = build_model


# ------------------------------------------------------------------ importing upstream

def _standin_module(name: str, doc: str, **attrs) -> types.ModuleType:
    import importlib.machinery

    mod = types.ModuleType(name)
    mod.__spec__ = importlib.machinery.ModuleSpec(name, None)
    mod.__doc__ = doc
    mod.__stomax_standin__ = True
    for k, v in attrs.items():
        setattr(mod, k, v)
    return mod


def install_import_standins() -> list[str]:
    """Stand-ins for what ``bfn_base`` imports, only where the real package is missing:
    ``torch_scatter`` (functional, :func:`_bfn_common.install_torch_scatter_standin`),
    ``torch_geometric`` (import-only, the shared stubs of :mod:`stomax_adapters._upstream`),
    ``torchdiffeq`` and ``absl`` (import-only; ``absl.logging`` is Python's logging).
    Returns the names stood in for."""
    import logging

    done = []
    if bfn.install_torch_scatter_standin():
        done.append("torch_scatter")
    if missing_module("torch_geometric"):
        from . import _upstream

        done.extend(n for n in _upstream.install_stubs() if n == "torch_geometric")
    if missing_module("torchdiffeq"):
        def odeint(*a, **k):
            raise AdapterError("torchdiffeq is a stomax import-only stand-in; pip install torchdiffeq")
        sys.modules["torchdiffeq"] = _standin_module("torchdiffeq", "stomax import-only stand-in", odeint=odeint)
        done.append("torchdiffeq")
    if missing_module("absl"):
        absl = _standin_module("absl", "stomax import-only stand-in", logging=logging.getLogger("absl"))
        sys.modules["absl"] = absl
        sys.modules["absl.logging"] = absl.logging
        done.append("absl")
    return done


def import_bfn_base(checkout) -> types.ModuleType:
    """Import GeoBFN's ``core.model.bfn.bfn_base`` from ``checkout`` (a clear error if it fails)."""
    root = str(Path(checkout).expanduser().resolve())
    ADAPTER.verify_checkout(Path(root))
    ADAPTER.prepare_runtime()
    standins = install_import_standins()
    if root not in sys.path:
        sys.path.insert(0, root)
    try:
        return importlib.import_module(MODULE)
    except Exception as exc:  # noqa: BLE001 - turned into one clear message
        raise AdapterError(
            f"cannot import GeoBFN's {MODULE} from {root}: {type(exc).__name__}: {exc}. "
            "GeoBFN needs torch, torch_scatter (stood in by stomax if missing), torch_geometric, "
            "torchdiffeq and absl-py: `pip install torch_geometric torchdiffeq absl-py` and "
            "`pip install torch_scatter -f https://data.pyg.org/whl/torch-<version>+cpu.html`"
            + (f" (stand-ins in use: {', '.join(standins)})" if standins else "")) from exc


# ------------------------------------------------------------------------ the adapter

class GeoBFNAdapter(Adapter):
    name = "geobfn"
    summary = ("GeoBFN (AlgoMole/GeoBFN): bfn4MolEGNN.forward, coordinates + charge as continuous "
               "BFNs in x0-form; native = markov + posterior with the +-10 sender clamp")
    module = MODULE
    module_file = MODULE_FILE
    patch_class = CLASS
    patch_markers = ("class bfn4MolEGNN(", "def interdependency_modeling(",
                     "self, n_nodes, edge_index, sample_steps=None, edge_attr=None, segment_ids=None",
                     "def zero_center_of_mass(")
    checkout_markers = ("geobfn_train.py", MODULE_FILE, "configs/bfn4molgen.yaml")
    options = dict(bfn.BFN_OPTIONS)

    def claims(self, target) -> bool:
        cls = target if isinstance(target, type) else type(target)
        return isinstance(cls, type) and any(
            c.__name__ == CLASS and c.__module__.endswith("bfn_base") for c in cls.__mro__)

    def patch_points(self, target) -> list[PatchPoint]:
        if not self.claims(target):
            raise AdapterError(f"the geobfn adapter patches {CLASS}, not {target!r}")

        def build(native, active):
            def forward(self, n_nodes, edge_index, sample_steps=None, edge_attr=None, segment_ids=None):
                return geobfn_forward(self, active(), n_nodes, edge_index, sample_steps=sample_steps,
                                      edge_attr=edge_attr, segment_ids=segment_ids)
            return forward

        points = [PatchPoint(target, "forward", build)]
        if isinstance(target, type) and not torch.cuda.is_available():
            points.append(PatchPoint(target, "__init__", lambda native, active: _cpu_init(native)))
        return points

    def prepare_runtime(self) -> None:
        """CPU workarounds for a patched GeoBFN process (idempotent): torch_scatter stand-in if
        missing, relaxed ``torch.load``."""
        bfn.install_torch_scatter_standin()
        bfn.relax_torch_load()
        _matplotlib_compat()

    # ------------------------------------------------------------------- bench hooks
    def load_model(self, model_path=None, checkout=None, device: str = "cpu"):
        """``model_path``: a GeoBFN Lightning checkpoint (``.ckpt``) or its experiment directory
        (``logs/<project>/<exp>`` with ``config.yaml`` and ``checkpoints/last*.ckpt``);
        ``checkout``: the GeoBFN repository root (needed for the code and default config)."""
        import yaml

        if checkout is None:
            raise AdapterError("the geobfn adapter needs checkout= (the GeoBFN repository root)")
        if model_path is None:
            raise AdapterError("the geobfn adapter needs model_path= (a GeoBFN .ckpt or experiment dir)")
        mod = import_bfn_base(checkout)
        path = Path(model_path).expanduser().resolve()
        if path.is_dir():
            cands = sorted((path / "checkpoints").glob("last*.ckpt")) or sorted(path.glob("**/*.ckpt"))
            if not cands:
                raise AdapterError(f"no .ckpt file under {path}")
            ckpt_path = cands[-1]
        else:
            ckpt_path = path
        cfg_file = next((p / "config.yaml" for p in [ckpt_path.parent, *ckpt_path.parents][:3]
                         if (p / "config.yaml").is_file()), None)
        cfg = yaml.safe_load(cfg_file.read_text()) if cfg_file else {}
        base = _read_upstream_config(checkout)
        for section in ("dataset", "dynamics"):
            merged = dict(base.get(section) or {})
            merged.update(cfg.get(section) or {})
            cfg[section] = merged
        dyn = cfg.get("dynamics", {})
        ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        state = ckpt.get("state_dict", ckpt)
        state = {k[len("dynamics."):]: v for k, v in state.items() if k.startswith("dynamics.")} or state
        in_node_nf = int(dyn.get("in_node_nf", 16))
        model = _construct(
            getattr(mod, CLASS), in_node_nf, int(dyn.get("hidden_nf", 256)), device=device,
            n_layers=int(dyn.get("n_layers", 9)), sigma1_coord=float(dyn.get("sigma1_coord", 0.001)),
            sigma1_charges=float(dyn.get("sigma1_charges", 0.15)), bins=int(dyn.get("bins", 9)),
            beta1=float(dyn.get("beta1", 2.0)), sample_steps=int(dyn.get("sample_steps", 1000)),
            no_diff_coord=bool(dyn.get("no_diff_coord", False)),
            charge_discretised_loss=bool(dyn.get("charge_discretised_loss", True)),
            charge_clamp=bool(dyn.get("charge_clamp", True)), t_min=float(dyn.get("t_min", 1e-4)))
        model.load_state_dict(state)
        model.eval()
        ds = cfg.get("dataset", {})
        model._stomax_info = {
            "checkpoint": str(ckpt_path),
            "checkpoint_sha256": hashlib.sha256(ckpt_path.read_bytes()).hexdigest(),
            "upstream_commit": _git_commit(checkout),
            "dataset": ds.get("name", "qm9"),
            "atomic_nb": list(ds.get("atomic_nb", [1, 6, 7, 8, 9])),
            "remove_h": bool(ds.get("remove_h", False)),
            "atom_decoder": list(ds.get("atom_decoder", QM9_ATOM_DECODER)),
            "n_node_histogram": list(ds.get("n_node_histogram") or []),
            "pos_normalizer": float(ds.get("normalizer_dict", {}).get("pos", 2.0)),
        }
        return model

    def sample_molecules(self, model, n_samples: int, sampler, *, n_steps=None, seed: int = 0,
                         first_index: int = 0, batch_size: int = 100, progress=None) -> dict:
        """Sample with GeoBFN's own ``forward`` patched with ``sampler``.  Atom counts come from
        the config's ``n_node_histogram``, drawn per molecule from ``(seed, index)``; positions
        are scaled by the dataset's ``pos`` normaliser (2.0 on QM9); charges are decoded to atom
        types by the nearest anchor ``(2 Z - 1) / max(Z) - 1`` as GeoBFN's ``charge_decode``."""
        import stomax
        from stomax.noise import molecule_seed

        info = getattr(model, "_stomax_info", {})
        if not info.get("n_node_histogram"):
            raise SamplerValueError("geobfn sample_molecules needs the atom-count histogram of the "
                                    "model's config: load the model with load_model()")
        if isinstance(sampler, str):
            sampler = stomax.sampler(sampler)
        hist = np.asarray(info["n_node_histogram"], dtype=np.float64)
        hist = hist / hist.sum()
        atomic_nb = list(info.get("atomic_nb", [1, 6, 7, 8, 9]))
        remove_h = bool(info.get("remove_h", False))
        anchors = torch.tensor([(2 * k - 1) / max(atomic_nb) - 1 for k in atomic_nb[remove_h:]])
        scale = float(info.get("pos_normalizer", 2.0))
        counts = [int(np.random.default_rng(molecule_seed(seed, first_index + i) % (2**63)).choice(len(hist), p=hist))
                  for i in range(n_samples)]
        n_max = max(counts) if counts else 0
        positions = np.zeros((n_samples, n_max, 3), dtype=np.float32)
        atom_types = np.zeros((n_samples, n_max), dtype=np.int64)
        charges = np.zeros((n_samples, n_max), dtype=np.float32)
        node_mask = np.zeros((n_samples, n_max), dtype=bool)
        device = model.device
        if sampler.rng == "global":
            torch.manual_seed(seed)
        done = 0
        while done < n_samples:
            idx = list(range(done, min(done + batch_size, n_samples)))
            sizes = [counts[i] for i in idx]
            seg = torch.cat([torch.full((n,), k, dtype=torch.long) for k, n in enumerate(sizes)]).to(device)
            edges = _full_edges(sizes).to(device)
            with stomax.use(model, sampler) as active:
                active.molecules_seen = first_index + done
                with torch.no_grad():
                    traj = model(n_nodes=int(seg.numel()), edge_index=edges, sample_steps=n_steps,
                                 segment_ids=seg)
            x, h = traj[-1]
            kinds = (h[:, :1].cpu() - anchors).abs().argmin(dim=-1)
            start = 0
            for k, (i, n) in enumerate(zip(idx, sizes)):
                positions[i, :n] = (x[start:start + n].detach().cpu().numpy() * scale)
                atom_types[i, :n] = kinds[start:start + n].numpy()
                charges[i, :n] = np.asarray(atomic_nb[remove_h:])[kinds[start:start + n].numpy()]
                node_mask[i, :n] = True
                start += n
            done = idx[-1] + 1
            if progress is not None:
                progress(done)
        return {"positions": positions, "atom_types": atom_types, "node_mask": node_mask,
                "charges": charges}

    def describe_model(self, model) -> dict:
        info = dict(getattr(model, "_stomax_info", {}))
        out = {k: info[k] for k in ("checkpoint", "checkpoint_sha256", "upstream_commit", "dataset")
               if k in info}
        out["atom_decoder"] = list(info.get("atom_decoder", QM9_ATOM_DECODER))
        out["sigma1_coord"] = bfn.as_float(model.sigma1_coord)
        out["sigma1_charges"] = bfn.as_float(model.sigma1_charges)
        out["native_sample_steps"] = int(model.sample_steps)
        return out


def _matplotlib_compat() -> None:
    """GeoBFN's ``core/evaluation/visualization.py`` (run at the end of ``geobfn_train.py
    --test``) uses ``Axes3D.w_xaxis``, removed in matplotlib 3.8: alias it to ``xaxis`` (and
    y, z) when missing, so the upstream script finishes.  Nothing else is touched."""
    try:
        from mpl_toolkits.mplot3d import Axes3D
    except Exception:  # noqa: BLE001 - no matplotlib: nothing to do
        return
    for axis in ("x", "y", "z"):
        if not hasattr(Axes3D, f"w_{axis}axis"):
            setattr(Axes3D, f"w_{axis}axis", property(lambda self, a=axis: getattr(self, f"{a}axis")))


def _full_edges(sizes) -> torch.Tensor:
    """Fully connected edges (no self loops) within each molecule of a flat batch."""
    parts, start = [], 0
    for n in sizes:
        i, j = torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij")
        keep = i != j
        parts.append(torch.stack([i[keep], j[keep]]) + start)
        start += n
    return torch.cat(parts, dim=1) if parts else torch.zeros((2, 0), dtype=torch.long)


def _git_commit(checkout) -> str | None:
    try:
        return subprocess.run(["git", "-C", str(checkout), "rev-parse", "HEAD"], capture_output=True,
                              text=True, timeout=10).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def _read_upstream_config(checkout) -> dict:
    """The checkout's ``configs/bfn4molgen.yaml`` with GeoBFN's custom tags (``!ENV``, ``!SUB``,
    ``!PATHJOIN``) read as plain values (``${name:-default}`` -> default); {} if unreadable."""
    import re

    import yaml

    class _Loader(yaml.SafeLoader):
        pass

    def tag(loader, node):
        if isinstance(node, yaml.ScalarNode):
            v = loader.construct_scalar(node)
            m = re.fullmatch(r"\$\{[^:}]*:-([^}]*)\}", str(v))
            return yaml.safe_load(m.group(1)) if m else v
        return None

    for t in ("!ENV", "!SUB", "!PATHJOIN"):
        _Loader.add_constructor(t, tag)
    try:
        return yaml.load((Path(checkout) / "configs" / "bfn4molgen.yaml").read_text(), Loader=_Loader) or {}
    except (OSError, yaml.YAMLError):
        return {}


ADAPTER = GeoBFNAdapter()


# ------------------------------------------------------------------------ plugin hooks

@hookimpl
def stomax_adapters():
    return [ADAPTER]


@hookimpl
def schedule(model, t):
    """``(mu_t, sigma_t)`` of GeoBFN's coordinate BFN at BFN time ``t`` (0 = prior, 1 = data).
    The charge variable's schedule is ``_bfn_common.bfn_schedule(t, model.sigma1_charges)``."""
    if not ADAPTER.claims(model):
        return None
    return bfn.bfn_schedule(bfn.as_float(t), bfn.as_float(model.sigma1_coord))


@hookimpl
def predict_eps(model, x_t, t, context):
    """Coordinate ``eps_hat`` of GeoBFN's network at BFN time ``t`` for input mean ``x_t``
    ``(n_nodes, 3)``.  ``context``: ``edge_index``, ``segment_ids``, optional ``mu_charge_t``
    ``(n_nodes, 1)`` (default zeros) and ``edge_attr``.  The x0 predictions are left in
    ``context["x0_hat"]`` as ``(coords, charge)``."""
    if not ADAPTER.claims(model):
        return None
    t = bfn.as_float(t)
    n = x_t.shape[0]
    ctx = context if context is not None else {}
    mu_charge = ctx.get("mu_charge_t")
    if mu_charge is None:
        mu_charge = torch.zeros((n, 1), dtype=x_t.dtype, device=x_t.device)
    t_net = torch.clamp(torch.ones((n, 1), device=x_t.device) * t, min=model.t_min)
    coord_pred, k_hat = model.interdependency_modeling(
        time=t_net, mu_charge_t=mu_charge, mu_pos_t=x_t,
        gamma_coord=1 - torch.pow(model.sigma1_coord, 2 * t_net),
        gamma_charge=1 - torch.pow(model.sigma1_charges, 2 * t_net),
        edge_index=ctx["edge_index"], edge_attr=ctx.get("edge_attr"), segment_ids=ctx.get("segment_ids"),
        inference=True)
    ctx["x0_hat"] = (coord_pred, _charge_x0(model, k_hat))
    return bfn.predict_eps_from_x0(x_t, coord_pred, t, bfn.as_float(model.sigma1_coord))


def _prepare_if_patched_process() -> None:
    """``stomax run --repo geobfn`` loads this plugin (through ``$STOMAX_PATCH``) before GeoBFN's
    ``bfn_base`` is imported, but ``autopatch.activate`` calls ``prepare_runtime`` only after
    that import -- too late for a missing ``torch_scatter`` (imported at the top of
    ``bfn_base``).  So, in such a process, the CPU workarounds run here, at plugin load."""
    import json
    import os

    raw = os.environ.get("STOMAX_PATCH")
    if not raw:
        return
    try:
        repo = json.loads(raw).get("repo")
    except (ValueError, AttributeError):
        return
    if repo == ADAPTER.name:
        ADAPTER.prepare_runtime()


_prepare_if_patched_process()
