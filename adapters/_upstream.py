"""Helpers shared by the adapters that run upstream code (EDM, UniGEM, GeoBFN).

* :func:`import_checkout` imports modules from an upstream checkout.  EDM and UniGEM are forks
  with the same top-level package names (``equivariant_diffusion``, ``egnn``, ``qm9``,
  ``configs``, ``utils``), so importing one after the other first evicts the other's modules
  from ``sys.modules`` (objects already built keep working; only fresh imports change).
* :func:`install_stubs` makes UniGEM importable where its compiled dependencies are missing
  (see the docstring: the stubs are import-only and never shadow a real installation).
* :func:`git_commit`, :func:`sha256_file`: what a benchmark manifest records.

Nothing here copies upstream code; the checkouts are only imported and run.
"""
from __future__ import annotations

import hashlib
import importlib
import importlib.util
import subprocess
import sys
import types
from pathlib import Path
from typing import Iterable

#: top-level names an EDM-family checkout puts on ``sys.path``
CHECKOUT_TOPLEVEL = ("equivariant_diffusion", "egnn", "qm9", "configs", "utils", "core")

#: modules that :func:`install_stubs` may provide (only when the real one is not installed)
STUBBED = ("torch_scatter", "torch_sparse", "torch_cluster", "torch_geometric", "ase")


# ------------------------------------------------------------------------------ imports

def _module_root(mod) -> Path | None:
    f = getattr(mod, "__file__", None)
    if not f:
        try:  # a namespace package recomputes its path through its parent, which may be gone
            paths = list(getattr(mod, "__path__", []) or [])
        except (KeyError, AttributeError):
            paths = []
        f = paths[0] if paths else None
    return Path(f).resolve() if f else None


def _belongs_to(mod, root: Path) -> bool:
    p = _module_root(mod)
    return p is not None and (p == root or root in p.parents)


def import_checkout(checkout, modules: Iterable[str]) -> list[types.ModuleType]:
    """Import ``modules`` (dotted names, e.g. ``"qm9.models"``) from the checkout at ``checkout``.

    Any module under :data:`CHECKOUT_TOPLEVEL` that was imported from *another* directory is
    evicted from ``sys.modules`` first, and ``checkout`` goes to the front of ``sys.path``.
    """
    root = Path(checkout).expanduser().resolve()
    if not root.is_dir():
        raise FileNotFoundError(f"upstream checkout {root} does not exist")
    for name in list(sys.modules):
        top = name.split(".", 1)[0]
        if top in CHECKOUT_TOPLEVEL:
            mod = sys.modules.get(name)
            if mod is not None and not _belongs_to(mod, root):
                del sys.modules[name]
    importlib.invalidate_caches()
    s = str(root)
    while s in sys.path:
        sys.path.remove(s)
    sys.path.insert(0, s)
    return [importlib.import_module(m) for m in modules]


def forget_checkout(checkout) -> None:
    """Undo :func:`import_checkout`: drop the checkout's modules from ``sys.modules`` and its
    root from ``sys.path`` (objects already built keep working).  Tests call it on teardown so
    a later ``import qm9`` does not silently get this checkout's module."""
    root = Path(checkout).expanduser().resolve()
    for name in list(sys.modules):
        if name.split(".", 1)[0] in CHECKOUT_TOPLEVEL:
            mod = sys.modules[name]
            if mod is not None and _belongs_to(mod, root):
                del sys.modules[name]
    s = str(root)
    while s in sys.path:
        sys.path.remove(s)
    importlib.invalidate_caches()


# ------------------------------------------------------------------------------ stubs

def missing_module(name: str) -> bool:
    """True when ``name`` is neither imported nor importable (a stand-in may take its place)."""
    if name in sys.modules:
        return False
    try:
        return importlib.util.find_spec(name) is None
    except (ImportError, ValueError):
        return True


def _unavailable(what: str):
    def fn(*args, **kwargs):
        raise ImportError(f"{what} is a stomax import-only stub (the real package is not installed); "
                          f"this code path of the upstream model needs the real package")
    fn.__name__ = what.rsplit(".", 1)[-1]
    return fn


def _scatter(src, index, dim=-1, out=None, dim_size=None, reduce="sum"):
    """torch-only ``torch_scatter.scatter`` (sum / add / mean / max / min) -- enough for the
    UniGEM sampling path (property heads pool atoms per molecule)."""
    import torch

    dim = dim if dim >= 0 else src.dim() + dim
    if dim_size is None:
        dim_size = int(index.max().item()) + 1 if index.numel() else 0
    idx = index
    if idx.dim() == 1 and src.dim() > 1:
        shape = [1] * src.dim()
        shape[dim] = -1
        idx = idx.view(shape).expand_as(src)
    size = list(src.shape)
    size[dim] = dim_size
    red = {"sum": "sum", "add": "sum", "mean": "mean", "max": "amax", "min": "amin"}[reduce]
    base = torch.zeros(size, dtype=src.dtype, device=src.device)
    res = base.scatter_reduce(dim, idx, src, reduce=red, include_self=False)
    if out is not None:
        out.copy_(res)
        return out
    return res


def install_stubs() -> list[str]:
    """Insert import-only stand-ins for UniGEM's compiled dependencies that are not installed.

    UniGEM's ``egnn`` package imports ``torch_scatter``, ``torch_sparse``, ``torch_cluster``,
    ``torch_geometric`` and ``ase`` at module level although its default sampling path (EGNN /
    DGAP dynamics) needs none of them beyond a per-molecule ``scatter``.  For each module that
    is genuinely missing (``importlib.util.find_spec`` finds nothing), a stub goes into
    ``sys.modules``: ``torch_scatter.scatter / scatter_add / scatter_mean`` are implemented
    with ``torch.Tensor.scatter_reduce``; everything else (``torch_geometric.nn.MessagePassing``,
    ``torch_sparse.SparseTensor``, ``torch_cluster.radius_graph``, ...) only exists so class
    definitions import, and raises ``ImportError`` when used.  A real installation is never
    shadowed.  Returns the names stubbed by this call.
    """
    import torch

    done: list[str] = []

    def mod(name: str) -> types.ModuleType:
        import importlib.machinery

        m = types.ModuleType(name)
        m.__spec__ = importlib.machinery.ModuleSpec(name, None)  # find_spec() must not fail on it
        m.__stomax_stub__ = True
        m.__doc__ = "stomax import-only stub (see stomax_adapters._upstream.install_stubs)"
        sys.modules[name] = m
        return m

    if missing_module("torch_scatter"):
        m = mod("torch_scatter")
        m.scatter = _scatter
        m.scatter_add = lambda src, index, dim=-1, out=None, dim_size=None: _scatter(src, index, dim, out, dim_size, "sum")
        m.scatter_mean = lambda src, index, dim=-1, out=None, dim_size=None: _scatter(src, index, dim, out, dim_size, "mean")
        m.scatter_max = _unavailable("torch_scatter.scatter_max")
        done.append("torch_scatter")
    if missing_module("torch_sparse"):
        m = mod("torch_sparse")

        class SparseTensor:  # noqa: D401 - stub
            def __init__(self, *a, **k):
                _unavailable("torch_sparse.SparseTensor")()

        m.SparseTensor = SparseTensor
        done.append("torch_sparse")
    if missing_module("torch_cluster"):
        m = mod("torch_cluster")
        m.radius_graph = _unavailable("torch_cluster.radius_graph")
        m.knn_graph = _unavailable("torch_cluster.knn_graph")
        done.append("torch_cluster")
    if missing_module("torch_geometric"):
        g = mod("torch_geometric")
        nn_ = mod("torch_geometric.nn")
        inits = mod("torch_geometric.nn.inits")

        class MessagePassing(torch.nn.Module):
            def __init__(self, *a, **k):
                super().__init__()

            def propagate(self, *a, **k):
                _unavailable("torch_geometric.nn.MessagePassing.propagate")()

        nn_.MessagePassing = MessagePassing
        inits.glorot_orthogonal = _unavailable("torch_geometric.nn.inits.glorot_orthogonal")
        nn_.inits = inits
        g.nn = nn_
        done.append("torch_geometric")
    if missing_module("ase"):
        a = mod("ase")
        data = mod("ase.data")
        import numpy as np

        data.atomic_masses = np.ones(119)  # only read by output heads UniGEM's sampling path skips
        a.data = data
        done.append("ase")
    return done


# ---------------------------------------------------------------------------- describing

def sha256_file(path) -> str | None:
    p = Path(path)
    if not p.is_file():
        return None
    h = hashlib.sha256()
    with open(p, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def git_commit(checkout) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(checkout), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


# ------------------------------------------------------------------ tiny random-weight models

def tiny_args(flavour: str = "edm", dataset: str = "qm9", *, nf: int = 32, n_layers: int = 2,
              timesteps: int = 1000, **overrides):
    """An ``argparse.Namespace`` like the ``args.pickle`` EDM's / UniGEM's ``main_qm9.py`` writes
    (their published settings: polynomial_2 schedule, precision 1e-5, l2 loss, norm [1, 4, 10],
    EMA), shrunk to ``nf`` x ``n_layers``.  ``dataset="geom"`` gives the GEOM-Drugs settings
    (no charges).  UniGEM: the README's DGAP model with the atom-type and property heads."""
    import argparse

    a = dict(
        exp_name="stomax_tiny", model="egnn_dynamics", probabilistic_model="diffusion",
        diffusion_steps=timesteps, diffusion_noise_schedule="polynomial_2", diffusion_noise_precision=1e-5,
        diffusion_loss_type="l2", n_epochs=1, batch_size=4, lr=1e-4, brute_force=False, actnorm=True,
        break_train_epoch=False, dp=False, condition_time=True, clip_grad=True, trace="hutch",
        n_layers=n_layers, inv_sublayers=1, nf=nf, tanh=True, attention=True, norm_constant=1,
        sin_embedding=False, ode_regularization=0.001, dataset=dataset, datadir="qm9/temp",
        filter_n_atoms=None, dequantization="argmax_variational", n_report_steps=1, wandb_usr=None,
        no_wandb=True, online=False, no_cuda=True, save_model=True, generate_epochs=1, num_workers=0,
        test_epochs=1, data_augmentation=False, conditioning=[], resume=None, start_epoch=0,
        ema_decay=0.9999, augment_noise=0, n_stability_samples=4, normalize_factors=[1, 4, 10],
        remove_h=False, include_charges=(dataset == "qm9"), visualize_every_batch=1e8,
        normalization_factor=1, aggregation_method="sum", cuda=False, context_node_nf=0, current_epoch=0,
    )
    if dataset == "geom":
        a.update(filter_molecule_size=None, sequential=False)
    if flavour == "unigem":
        a.update(model="DGAP", property_pred=1, atom_type_pred=1, branch_layers_num=1,
                 target_property="lumo", sep_noisy_node=1, use_prop_pred=1, prediction_threshold_t=10,
                 freeze_gradient=False, bfn_schedule=0, bfn_str=0, optimal_sampling=0, finetune=False)
    a.update(overrides)
    return argparse.Namespace(**a)


def build_model(checkout, args, *, seed: int = 0, flavour: str = "edm"):
    """Build ``args``'s model with the checkout's own ``qm9.models.get_model`` (random weights
    from ``torch.manual_seed(seed)``); returns ``(model, nodes_dist, dataset_info)``."""
    import contextlib
    import io

    import torch

    if flavour == "unigem":
        install_stubs()
    models, datasets_config = import_checkout(checkout, ["qm9.models", "configs.datasets_config"])
    info = datasets_config.get_dataset_info(args.dataset, args.remove_h)
    torch.manual_seed(seed)
    with contextlib.redirect_stdout(io.StringIO()):  # upstream prints its whole schedule
        model, nodes_dist, _ = models.get_model(args, torch.device("cpu"), info, None)
    model.eval()
    return model, nodes_dist, info


def save_model_dir(model, args, out) -> Path:
    """Write ``out/args.pickle`` + ``generative_model_ema.npy`` + ``generative_model.npy`` (torch.save
    state dicts, the names ``eval_analyze.py`` loads)."""
    import pickle

    import torch

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "args.pickle", "wb") as fh:
        pickle.dump(args, fh)
    torch.save(model.state_dict(), out / "generative_model_ema.npy")
    torch.save(model.state_dict(), out / "generative_model.npy")
    return out
