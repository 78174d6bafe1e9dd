"""What the adapters that run upstream code (EDM, UniGEM, GeoBFN) share: importing a checkout,
and the compatibility shims, each a context manager that restores what it changed.

* :func:`import_checkout` imports modules from an upstream checkout.  EDM and UniGEM are forks
  with the same top-level package names (``equivariant_diffusion``, ``egnn``, ``qm9``,
  ``configs``, ``utils``), so importing one after the other first evicts the other's modules
  from ``sys.modules`` (objects already built keep working; only fresh imports change).
* :func:`stand_ins`: import-only stand-ins for compiled dependencies that are not installed
  (a working pure-torch ``torch_scatter``), removed from ``sys.modules`` on exit.
* :func:`cuda_on_cpu`: without CUDA, ``torch.linspace(device="cuda:0")`` (hard-coded in GeoBFN
  and UniGEM) builds on the CPU.
* :func:`trusted_torch_load`: ``torch.load`` defaults to ``weights_only=False`` (Lightning
  checkpoints pickle their config; trusted files only) and, without CUDA, ``map_location="cpu"``.
* :func:`matplotlib_compat`: ``Axes3D.w_xaxis`` (removed in matplotlib 3.8, used by GeoBFN's
  plotting) aliased to ``xaxis``.

Nothing here copies upstream code; the checkouts are only imported and run.
"""
from __future__ import annotations

import contextlib
import importlib
import importlib.machinery
import importlib.util
import logging
import subprocess
import sys
import types
import warnings
from pathlib import Path
from typing import Callable, Iterable, Iterator

import torch

from stomax.errors import AdapterError, MissingInputError, StomaxWarning

#: top-level names an EDM-family checkout puts on ``sys.path``
CHECKOUT_TOPLEVEL = ("equivariant_diffusion", "egnn", "qm9", "configs", "utils", "core")

#: modules :func:`stand_ins` may provide (only when the real one is not installed)
STAND_INS = ("torch_scatter", "torch_sparse", "torch_cluster", "torch_geometric", "ase", "torchdiffeq", "absl")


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
        raise MissingInputError(f"upstream checkout {root} does not exist")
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


# ---------------------------------------------------------------------------- stand-ins

def missing_module(name: str) -> bool:
    """True when ``name`` is neither imported nor importable (a stand-in may take its place)."""
    if name in sys.modules:
        return False
    try:
        return importlib.util.find_spec(name) is None
    except (ImportError, ValueError):
        return True


def _unavailable(what: str) -> Callable:
    def fn(*args, **kwargs):
        raise AdapterError(f"{what} is a stomax import-only stand-in (the real package is not "
                           "installed); this code path of the upstream model needs the real package")
    fn.__name__ = what.rsplit(".", 1)[-1]
    return fn


def scatter(src, index, dim=-1, out=None, dim_size=None, reduce="sum"):
    """Pure-torch ``torch_scatter.scatter`` (sum / add / mean / max / min / mul) -- enough for
    the GeoBFN and UniGEM sampling paths."""
    dim = dim if dim >= 0 else src.dim() + dim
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


def _scatter_reduce(reduce: str, with_arg: bool = False):
    def fn(src, index, dim=-1, out=None, dim_size=None):
        res = scatter(src, index, dim, out, dim_size, reduce)
        return (res, None) if with_arg else res
    fn.__name__ = f"scatter_{reduce}"
    return fn


def _module(name: str, **attrs) -> types.ModuleType:
    mod = types.ModuleType(name)
    mod.__spec__ = importlib.machinery.ModuleSpec(name, None)  # find_spec() must not fail on it
    mod.__doc__ = "stomax import-only stand-in (see stomax_adapters.compat.stand_ins)"
    mod.__stomax_standin__ = True
    for k, v in attrs.items():
        setattr(mod, k, v)
    return mod


def _stand_in_modules(name: str) -> dict[str, types.ModuleType]:
    """The modules standing in for the package ``name``."""
    if name == "torch_scatter":
        return {name: _module(name, scatter=scatter, scatter_add=_scatter_reduce("sum"),
                              scatter_sum=_scatter_reduce("sum"), scatter_mean=_scatter_reduce("mean"),
                              scatter_max=_scatter_reduce("max", True), scatter_min=_scatter_reduce("min", True))}
    if name == "torch_sparse":
        class SparseTensor:
            def __init__(self, *a, **k):
                _unavailable("torch_sparse.SparseTensor")()
        return {name: _module(name, SparseTensor=SparseTensor)}
    if name == "torch_cluster":
        return {name: _module(name, radius_graph=_unavailable("torch_cluster.radius_graph"),
                              knn_graph=_unavailable("torch_cluster.knn_graph"))}
    if name == "torch_geometric":
        class MessagePassing(torch.nn.Module):
            def __init__(self, *a, **k):
                super().__init__()

            def propagate(self, *a, **k):
                _unavailable("torch_geometric.nn.MessagePassing.propagate")()

        inits = _module("torch_geometric.nn.inits",
                        glorot_orthogonal=_unavailable("torch_geometric.nn.inits.glorot_orthogonal"))
        nn_ = _module("torch_geometric.nn", MessagePassing=MessagePassing, inits=inits)
        return {name: _module(name, nn=nn_), "torch_geometric.nn": nn_, "torch_geometric.nn.inits": inits}
    if name == "ase":
        import numpy as np

        data = _module("ase.data", atomic_masses=np.ones(119))  # read only by heads sampling skips
        return {name: _module(name, data=data), "ase.data": data}
    if name == "torchdiffeq":
        return {name: _module(name, odeint=_unavailable("torchdiffeq.odeint"))}
    if name == "absl":
        log = logging.getLogger("absl")
        return {name: _module(name, logging=log), "absl.logging": log}
    raise KeyError(name)


_WARNED: list = []


@contextlib.contextmanager
def stand_ins(names: Iterable[str] = STAND_INS) -> Iterator[list[str]]:
    """For the block: a stand-in in ``sys.modules`` for each of ``names`` that is not installed
    (a real installation is never shadowed).  ``torch_scatter`` works (pure torch); the others
    exist so that upstream class definitions import, and raise a clear error when used.  On
    exit the stand-ins leave ``sys.modules`` (upstream modules imported inside keep theirs).
    Yields the names stood in for."""
    added: dict[str, types.ModuleType] = {}
    done = []
    for name in names:
        if missing_module(name):
            mods = _stand_in_modules(name)
            for k, m in mods.items():
                if k not in sys.modules:
                    sys.modules[k] = added[k] = m
            done.append(name)
    if "torch_scatter" in done and not _WARNED:
        _WARNED.append(True)  # once per process
        warnings.warn("torch_scatter is not installed: stomax uses a pure-torch stand-in for the "
                      "sampling path (install torch_scatter for training / full speed)", StomaxWarning,
                      stacklevel=3)
    try:
        yield done
    finally:
        for k, m in added.items():
            if sys.modules.get(k) is m:
                del sys.modules[k]


# ------------------------------------------------------------------------------ CPU / torch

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


@contextlib.contextmanager
def _replaced(owner, name: str, make: Callable[[Callable], Callable]) -> Iterator[None]:
    """``owner.name`` replaced by ``make(original)`` for the block; nested blocks of the same
    replacement reuse the outer one."""
    original = getattr(owner, name)
    if getattr(original, "__stomax_shim__", None) == make.__name__:
        yield
        return
    shim = make(original)
    shim.__stomax_shim__ = make.__name__
    shim.__wrapped__ = original
    setattr(owner, name, shim)
    try:
        yield
    finally:
        if getattr(owner, name) is shim:
            setattr(owner, name, original)


def _linspace_on_cpu(original):
    def linspace(*args, **kwargs):
        if "device" in kwargs:
            kwargs["device"] = cuda_to_cpu(kwargs["device"])
        return original(*args, **kwargs)
    return linspace


def cuda_on_cpu():
    """Without CUDA: ``torch.linspace(..., device="cuda...")`` builds on the CPU for the block
    (GeoBFN's ``bfn4MolEGNN.__init__`` and UniGEM's ``gaussian_basis``).  No-op with CUDA."""
    if torch.cuda.is_available():
        return contextlib.nullcontext()
    return _replaced(torch, "linspace", _linspace_on_cpu)


def _trusting_load(original):
    def load(f, *args, **kwargs):
        kwargs.setdefault("weights_only", False)
        if not torch.cuda.is_available() and not args:
            kwargs.setdefault("map_location", "cpu")
        return original(f, *args, **kwargs)
    return load


def trusted_torch_load():
    """For the block, ``torch.load`` defaults to ``weights_only=False`` (upstream Lightning
    checkpoints pickle their config: load only files you trust) and, without CUDA,
    ``map_location="cpu"``; explicit arguments win."""
    return _replaced(torch, "load", _trusting_load)


@contextlib.contextmanager
def matplotlib_compat() -> Iterator[None]:
    """``Axes3D.w_xaxis`` / ``w_yaxis`` / ``w_zaxis`` (removed in matplotlib 3.8; GeoBFN's
    plotting uses them) as aliases of ``xaxis`` ... for the block."""
    try:
        from mpl_toolkits.mplot3d import Axes3D
    except Exception:  # noqa: BLE001 - no matplotlib: nothing to alias
        yield
        return
    added = [a for a in ("x", "y", "z") if not hasattr(Axes3D, f"w_{a}axis")]
    for a in added:
        setattr(Axes3D, f"w_{a}axis", property(lambda self, a=a: getattr(self, f"{a}axis")))
    try:
        yield
    finally:
        for a in added:
            delattr(Axes3D, f"w_{a}axis")


# ---------------------------------------------------------------------------- describing

def git_commit(checkout) -> str | None:
    """The checkout's ``HEAD`` commit, or None (not a git repository, no git)."""
    try:
        out = subprocess.run(["git", "-C", str(checkout), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def place(module: torch.nn.Module, device) -> torch.nn.Module:
    """``module`` moved to ``device`` whole (in place): its parameters and buffers, and the
    tensors upstream code keeps as plain attributes, which ``Module.to`` does not move (GeoBFN's
    ``centers`` built on the hard-coded ``cuda:0`` and ``K_c``; UniGEM's BFN ``sigma1_coord``,
    ``K_c``, ...); a submodule's ``device`` attribute follows.  0-dim attribute tensors stay on
    the host: they mix with any device."""
    device = torch.device(device)
    module.to(device)
    for mod in module.modules():
        for name, value in list(vars(mod).items()):
            if isinstance(value, torch.Tensor) and value.dim() and value.device != device:
                setattr(mod, name, value.to(device))
        if isinstance(vars(mod).get("device"), (str, torch.device)):  # a plain attribute, not a property
            mod.device = device
    return module
