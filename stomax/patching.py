"""``stomax.use``: patch an upstream model (instance or class) for the length of a ``with`` block.

Each patched attribute is wrapped once.  The blocks in force on an attribute are kept per
thread: a patched method called from a thread uses the innermost block *that thread* entered
(on the instance or on any class of its MRO, whichever was entered last) and runs the native
code in a thread that entered none.  Leaving the last block of every thread puts the original
attribute back exactly (or removes it, if it lived on the class and the target was an
instance); an exception inside the block restores just the same.
"""
from __future__ import annotations

import contextlib
import itertools
import numbers
import threading
import types
from dataclasses import dataclass, field
from typing import Any, Iterator

from .adapter import Adapter, LoadedModel, PatchPoint
from .errors import PatchError, SamplerValueError
from .plugins import adapter_for
from .samplers import Sampler

_LOCK = threading.RLock()
_MISSING = object()
_ids = itertools.count(1)
#: stack key of a block that holds for every thread (a patched upstream process)
ALL_THREADS = 0
_BUSY = threading.local()  # attributes whose stomax body this thread is running

#: where the noise comes from: the global torch RNG in upstream order, or one generator per molecule
RNG_MODES = ("global", "per_molecule")


@dataclass
class ActivePatch:
    """What a patched method sees at call time: the sampler, the adapter options, the noise
    source (``rng``, ``seed``) and the number of molecules sampled so far under this block
    (per-molecule seeding across batches)."""

    sampler: Sampler
    adapter: Adapter
    options: dict[str, Any] = field(default_factory=dict)
    rng: str = "global"
    seed: int = 0
    molecules_seen: int = 0
    id: int = field(default_factory=lambda: next(_ids))


@dataclass
class _Slot:
    owner: Any
    attribute: str
    original: Any  # the raw object from owner.__dict__, or _MISSING
    stacks: dict[int, list[ActivePatch]]  # thread ident -> blocks, innermost last

    def empty(self) -> bool:
        return not any(self.stacks.values())


_SLOTS: dict[tuple[int, str], _Slot] = {}


def _native_callable(owner, attribute: str):
    """The currently effective attribute as a ``(self, *args, **kwargs)`` function."""
    if isinstance(owner, type):
        return getattr(owner, attribute)
    bound = getattr(owner, attribute)
    return lambda self, *a, **k: bound(*a, **k)


def _innermost(keys: list[tuple[int, str]]) -> ActivePatch | None:
    """The block this thread (or a process-wide block) entered last among the slots ``keys``."""
    me = threading.get_ident()
    best = None
    for key in keys:
        slot = _SLOTS.get(key)
        if slot is None:
            continue
        for who in (me, ALL_THREADS):
            stack = slot.stacks.get(who)
            if stack and (best is None or stack[-1].id > best.id):
                best = stack[-1]
    return best


def _install(point: PatchPoint, active: ActivePatch, me: int) -> _Slot:
    key = (id(point.owner), point.attribute)
    slot = _SLOTS.get(key)
    if slot is not None:
        slot.stacks.setdefault(me, []).append(active)
        return slot
    owner, attr = point.owner, point.attribute
    if not hasattr(owner, attr):
        raise PatchError(f"{owner!r} has no attribute {attr!r} to patch: the upstream code changed")
    original = owner.__dict__.get(attr, _MISSING) if hasattr(owner, "__dict__") else _MISSING
    slot = _Slot(owner, attr, original, {me: [active]})
    classes = owner.__mro__ if isinstance(owner, type) else type(owner).__mro__
    keys = [key] + [(id(c), attr) for c in classes if (id(c), attr) != key]
    native = _native_callable(owner, attr)
    body = point.build(native, lambda: _innermost(keys))

    def replacement(self, *args, **kwargs):
        busy = _BUSY.__dict__.setdefault("attrs", set())
        # native behaviour when this thread entered no block, and inside a stomax body of the same
        # attribute (an instance patch whose native is the class's patch must not run twice)
        if attr in busy or _innermost(keys) is None:
            return native(self, *args, **kwargs)
        busy.add(attr)
        try:
            return body(self, *args, **kwargs)
        finally:
            busy.discard(attr)

    replacement.__wrapped__ = native
    replacement.__name__ = getattr(body, "__name__", attr)
    replacement.__stomax_patch__ = True
    if isinstance(owner, type):
        setattr(owner, attr, replacement)
    else:
        setattr(owner, attr, types.MethodType(replacement, owner))
    _SLOTS[key] = slot
    return slot


def _uninstall(slot: _Slot, active: ActivePatch) -> None:
    for stack in slot.stacks.values():
        if active in stack:
            del stack[max(i for i, a in enumerate(stack) if a is active)]
    if not slot.empty():
        return
    if slot.original is _MISSING:
        try:
            delattr(slot.owner, slot.attribute)
        except AttributeError:
            pass
    else:
        setattr(slot.owner, slot.attribute, slot.original)
    _SLOTS.pop((id(slot.owner), slot.attribute), None)


def is_patched(owner, attribute: str) -> bool:
    return (id(owner), attribute) in _SLOTS


def active_patches() -> list[tuple[Any, str, list[ActivePatch]]]:
    """(owner, attribute, blocks of every thread) of everything patched right now."""
    return [(s.owner, s.attribute, [a for st in s.stacks.values() for a in st]) for s in _SLOTS.values()]


def resolve_sampler(sampler, params: dict) -> Sampler:
    from .plugins import make_sampler as make

    if isinstance(sampler, Sampler):
        if params:
            raise SamplerValueError("pass sampler parameters either to stomax.sampler(...) or to use(), not both")
        return sampler
    if not isinstance(sampler, str):
        raise SamplerValueError(f"sampler must be a name or a stomax.Sampler, got {type(sampler).__name__}")
    return make(sampler, **params)


def check_noise(rng: str, seed) -> int:
    """Validate the noise arguments of ``use`` / ``sample_molecules``; returns the seed."""
    if rng not in RNG_MODES:
        raise SamplerValueError(f"rng must be one of {RNG_MODES}, got {rng!r}")
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
        raise SamplerValueError(f"seed must be an integer, got {seed!r}")
    return int(seed)


@contextlib.contextmanager
def use(target, sampler="stomax", /, *, rng: str = "global", seed: int = 0, options: dict | None = None,
        all_threads: bool = False, **params) -> Iterator[ActivePatch]:
    """Inside the block, ``target``'s own sampling code runs with ``sampler``.

    ``target``: an upstream model instance or class, what an adapter's ``load_model()``
    returns (a :class:`~stomax.adapter.LoadedModel`: its upstream ``module`` is patched), or an
    adapter name (``"edm"``: the class of that codebase, which must already be imported).  ``sampler``: a name or a
    :class:`~stomax.samplers.Sampler`; ``params`` go to :func:`stomax.sampler`.  ``rng``:
    ``"global"`` (the global torch RNG in the upstream order: ``default`` reproduces native
    samples for the same ``torch.manual_seed``) or ``"per_molecule"`` (each molecule its own
    generator seeded from ``(seed, molecule index)``).  ``options``: adapter options, checked
    against the adapter's list.  ``all_threads``: the block holds for every thread (what a patched
    upstream process uses for its whole life); by default only for the thread that entered it.
    """
    s = resolve_sampler(sampler, params)
    seed = check_noise(rng, seed)
    if isinstance(target, LoadedModel):  # what an adapter's load_model() returns
        target = target.module
    adapter = adapter_for(target)
    options = adapter.check_options(dict(options or {}))
    if isinstance(target, str):
        target = adapter.default_target()
    active = ActivePatch(s, adapter, options, rng, seed)
    installed: list[_Slot] = []
    who = ALL_THREADS if all_threads else threading.get_ident()
    with _LOCK:
        try:
            for point in adapter.patch_points(target):
                installed.append(_install(point, active, who))
        except BaseException:
            for slot in reversed(installed):
                _uninstall(slot, active)
            raise
    try:
        with adapter.shims():
            yield active
    finally:
        with _LOCK:
            for slot in reversed(installed):
                _uninstall(slot, active)


__all__ = ["ActivePatch", "RNG_MODES", "active_patches", "check_noise", "is_patched", "use"]
