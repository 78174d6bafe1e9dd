"""A simulated accelerator for CPU-only tests: torch's ``meta`` device, with every host read of
a device value counted.

On the meta device a tensor has a shape, a dtype and a device but no data, and it mixes with
CPU tensors exactly as a CUDA tensor does (a 0-dim CPU tensor mixes, any other CPU tensor
raises "... is not on the expected device"), so a stray CPU tensor fails as it would on a GPU.
A *host read* is what stalls a CUDA stream: ``bool()`` / ``float()`` / ``.item()`` of a device
value, a copy of device data to the host (``.cpu()``, ``.tolist()``), and the operations whose
output size depends on the data (``nonzero``, boolean-mask indexing, ``repeat_interleave`` by a
tensor, ``torch.equal``).  :class:`SimulatedDevice` sees each of them (a ``TorchDispatchMode``),
records where it came from (the innermost frame outside torch: stomax, an upstream checkout,
or a test) and answers it so the code can go on: a model constant moved by :func:`to_meta`
(weights, schedule parameters) with its real value, anything computed with a stand-in --
``False`` / ``0`` for a scalar read (a device flag reads "nothing wrong"; a boolean read in
upstream code reads ``True``, so its asserts hold), ones for a copy to
the host (a mask reads as "every atom is real"), "all true" for the data-dependent operations.  Values computed from stand-ins mean nothing; what the tests
assert is *where* and *how often* the device is read, e.g. that the reads of a chain do not grow
with its number of steps (0 per step).
"""
from __future__ import annotations

import os
import sys
import traceback
from collections import Counter
from dataclasses import dataclass, field

import torch
from torch.utils._python_dispatch import TorchDispatchMode

aten = torch.ops.aten
META = torch.device("meta")
_TORCH_DIR = os.path.dirname(torch.__file__)
_HERE = os.path.abspath(__file__)
_REPO = os.path.dirname(os.path.dirname(_HERE))


def _is_meta(x) -> bool:
    return isinstance(x, torch.Tensor) and x.device.type == "meta"


def _site() -> tuple[str, str]:
    """(owner, "file:line function") of the innermost frame outside torch and this module."""
    for fr in reversed(traceback.extract_stack()):
        f = os.path.abspath(fr.filename)
        if f.startswith(_TORCH_DIR) or f == _HERE or "/contextlib.py" in f or "/pluggy/" in f:
            continue
        if f.endswith(os.path.join("stomax", "compat.py")):
            continue  # a stand-in for an upstream dependency (torch_scatter): the caller owns the read
        rel = os.path.relpath(f, _REPO)
        if rel.startswith(("stomax" + os.sep, "adapters" + os.sep, "stomax_adapters" + os.sep)):
            owner = "stomax"
        elif rel.startswith("tests" + os.sep):
            owner = "test"
        else:
            owner = "upstream"
        return owner, f"{rel if not rel.startswith('..') else f}:{fr.lineno} {fr.name}"
    return "unknown", "?"


@dataclass
class Read:
    op: str
    owner: str
    where: str


@dataclass
class SimulatedDevice(TorchDispatchMode):
    """Count (and answer) every host read of a meta tensor while active."""

    reads: list = field(default_factory=list)

    def __post_init__(self):
        super().__init__()

    def _record(self, op) -> str:
        owner, where = _site()
        self.reads.append(Read(str(op), owner, where))
        return owner

    def by_owner(self, owner: str = "stomax") -> list[Read]:
        return [r for r in self.reads if r.owner == owner]

    def summary(self, owner: str | None = None) -> Counter:
        return Counter(r.where for r in self.reads if owner is None or r.owner == owner)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        packet = func.overloadpacket
        if packet is aten._local_scalar_dense and _is_meta(args[0]):
            owner = self._record(func)
            x = args[0]
            real = _constant(x)
            if real is not None:
                return real.item()
            if x.dtype == torch.bool:  # stomax's flags read "nothing wrong"; upstream's asserts hold
                return owner == "upstream"
            return 0.0 if x.is_floating_point() else 0
        if packet is aten.is_nonzero and _is_meta(args[0]):
            return self._record(func) == "upstream"
        if packet in (aten._to_copy, aten.to) and _is_meta(args[0]):
            device = kwargs.get("device")
            if device is not None and torch.device(device).type == "cpu":
                self._record(func)
                x = args[0]
                real = _constant(x)
                if real is not None:
                    return real.clone().to(kwargs.get("dtype") or x.dtype)
                return torch.ones(x.shape, dtype=kwargs.get("dtype") or x.dtype)
        if packet is aten.copy_ and args[0].device.type == "cpu" and _is_meta(args[1]):
            self._record(func)
            return args[0].fill_(1)
        if packet is aten.equal and (_is_meta(args[0]) or _is_meta(args[1])):
            self._record(func)
            return True
        if packet is aten.nonzero and _is_meta(args[0]):
            self._record(func)
            x = args[0]
            idx = torch.nonzero(torch.ones(x.shape, dtype=torch.bool))
            return idx.to(META)
        if packet is aten.index and _is_meta(args[0]) and any(
                isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in args[1]):
            self._record(func)
            idx = [torch.nonzero(torch.ones(i.shape, dtype=torch.bool), as_tuple=True) if
                   isinstance(i, torch.Tensor) and i.dtype == torch.bool else (i,) for i in args[1]]
            flat = [j.to(META) if isinstance(j, torch.Tensor) else j for t in idx for j in t]
            return func(args[0], flat)
        out = func(*args, **kwargs)
        self._fold(func, args, kwargs, out)
        return out

    @staticmethod
    def _fold(func, args, kwargs, out) -> None:
        """An op whose meta inputs are all model constants makes a constant: its real value is
        computed on the CPU (schedule arithmetic on a table keeps its values; anything that
        touches a sample or a random draw does not)."""
        if not (isinstance(out, torch.Tensor) and out.device.type == "meta"):
            return
        flat = list(args) + list(kwargs.values())
        flat = [x for a in flat for x in (a if isinstance(a, (list, tuple)) else (a,))]
        metas = [x for x in flat if _is_meta(x)]
        if not metas or any(_constant(x) is None for x in metas):
            return

        def real(a):
            if isinstance(a, (list, tuple)):
                return type(a)(real(x) for x in a)
            return _constant(a) if _is_meta(a) else a
        kw = {k: (torch.device("cpu") if k == "device" else real(v)) for k, v in kwargs.items()}
        try:
            value = func(*[real(a) for a in args], **kw)
        except Exception:  # noqa: BLE001 - an op that cannot run on the CPU: no constant
            return
        if isinstance(value, torch.Tensor) and value.shape == out.shape and out.is_contiguous() \
                and out.storage_offset() == 0:
            _CONSTANTS[_key(out)] = (out, value.detach().contiguous().reshape(-1))


#: storage of a meta tensor made by :func:`to_meta` -> its real values (flat, on the CPU)
_CONSTANTS: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}


def _key(x: torch.Tensor) -> int:
    return x.untyped_storage()._cdata


def _constant(x: torch.Tensor) -> torch.Tensor | None:
    """The real values of ``x`` if it views a model constant moved by :func:`to_meta`."""
    entry = _CONSTANTS.get(_key(x))
    if entry is None:
        return None
    return torch.as_strided(entry[1], x.shape, x.stride(), x.storage_offset())


def _tensors(module: torch.nn.Module) -> dict:
    out = {}
    for mname, mod in module.named_modules():
        for name, value in list(vars(mod).items()) + list(mod.named_parameters(recurse=False)) + \
                list(mod.named_buffers(recurse=False)):
            if isinstance(value, torch.Tensor):
                out[(mname, name)] = value
    return out


def constant(values: torch.Tensor) -> torch.Tensor:
    """A meta tensor holding ``values`` for the simulation (a model constant made on the device:
    a host read of it is answered with ``values``)."""
    v = values.to(META)
    _CONSTANTS[_key(v)] = (v, values.detach().cpu().contiguous().reshape(-1))
    return v


def to_meta(module: torch.nn.Module) -> torch.nn.Module:
    """``module`` on the meta device, whole (in place): parameters, buffers and the tensors
    upstream keeps as plain attributes (:func:`stomax.compat.place`, what stomax's loaders do
    for a real device).  The model's constants keep their values for the simulation: a host
    read of one of them (a schedule parameter, say) is answered with its real value."""
    from stomax.compat import place

    before = {k: v.detach().cpu().clone() for k, v in _tensors(module).items()}
    place(module, META)
    for k, v in _tensors(module).items():
        if v.device.type == "meta" and k in before and v.is_contiguous() and v.storage_offset() == 0:
            # the meta tensor is kept alive with its values, so its storage key is never reused
            _CONSTANTS[_key(v)] = (v, before[k].reshape(-1))
    return module


def per_step(counts: dict[int, int]) -> float:
    """Host reads per step from reads counted at two chain lengths ``{n_steps: reads}``."""
    (n1, r1), (n2, r2) = sorted(counts.items())
    return (r2 - r1) / (n2 - n1)


if __name__ == "__main__":  # pragma: no cover - a quick look
    with SimulatedDevice() as sim:
        x = torch.ones(3, device=META)
        bool(x.sum() > 0)
    print(sim.reads, file=sys.stderr)
