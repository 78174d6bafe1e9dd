"""``stomax.use``: patch an upstream model (instance or class) for the length of a ``with`` block.

Each patched attribute is wrapped once.  Nested ``use`` blocks on the same attribute push a
new :class:`ActivePatch` onto a stack instead of wrapping the wrapper, so the innermost sampler
is in force and leaving a block restores the one outside it; leaving the last block puts the
original attribute back exactly (or removes it, if it lived on the class and the target was an
instance).  An exception inside the block restores just the same.
"""
from __future__ import annotations

import contextlib
import itertools
import threading
import types
from dataclasses import dataclass, field
from typing import Any, Iterator

from .adapter import Adapter, PatchPoint
from .errors import PatchError
from .plugins import adapter_for
from .samplers import Sampler

_LOCK = threading.RLock()
_MISSING = object()
_ids = itertools.count(1)


@dataclass
class ActivePatch:
    """What a patched method sees at call time."""

    sampler: Sampler
    adapter: Adapter
    options: dict[str, Any] = field(default_factory=dict)
    #: molecules sampled so far under this patch (per-molecule seeding across batches)
    molecules_seen: int = 0
    id: int = field(default_factory=lambda: next(_ids))


@dataclass
class _Slot:
    owner: Any
    attribute: str
    original: Any  # the raw object from owner.__dict__, or _MISSING
    stack: list[ActivePatch]


_SLOTS: dict[tuple[int, str], _Slot] = {}


def _native_callable(owner, attribute: str):
    """The currently effective attribute as a ``(self, *args, **kwargs)`` function."""
    if isinstance(owner, type):
        return getattr(owner, attribute)
    bound = getattr(owner, attribute)
    return lambda self, *a, **k: bound(*a, **k)


def _install(point: PatchPoint, active: ActivePatch) -> _Slot:
    key = (id(point.owner), point.attribute)
    slot = _SLOTS.get(key)
    if slot is not None:
        slot.stack.append(active)
        return slot
    owner, attr = point.owner, point.attribute
    if not hasattr(owner, attr):
        raise PatchError(f"{owner!r} has no attribute {attr!r} to patch: the upstream code changed")
    original = owner.__dict__.get(attr, _MISSING) if hasattr(owner, "__dict__") else _MISSING
    slot = _Slot(owner, attr, original, [active])
    replacement = point.build(_native_callable(owner, attr), lambda: slot.stack[-1])
    replacement.__stomax_patch__ = True
    if isinstance(owner, type):
        setattr(owner, attr, replacement)
    else:
        setattr(owner, attr, types.MethodType(replacement, owner))
    _SLOTS[key] = slot
    return slot


def _uninstall(slot: _Slot, active: ActivePatch) -> None:
    if active in slot.stack:
        # remove this block's entry wherever it is (blocks may exit out of order across threads)
        idx = max(i for i, a in enumerate(slot.stack) if a is active)
        del slot.stack[idx]
    if slot.stack:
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
    """(owner, attribute, stack) of everything patched right now."""
    return [(s.owner, s.attribute, list(s.stack)) for s in _SLOTS.values()]


def resolve_sampler(sampler, params: dict) -> Sampler:
    from . import sampler as make

    if isinstance(sampler, Sampler):
        if params:
            raise TypeError("pass sampler parameters either to stomax.sampler(...) or to use(), not both")
        return sampler
    return make(sampler, **params)


@contextlib.contextmanager
def use(target, sampler="stomax", /, **params) -> Iterator[ActivePatch]:
    """Inside the block, ``target``'s own sampling code runs with ``sampler``.

    ``target``: an upstream model instance or class, or an adapter name (``"edm"``: the class
    of that codebase, which must already be imported).  ``sampler``: a name or a
    :class:`~stomax.samplers.Sampler`; ``params`` go to :func:`stomax.sampler`.  Adapter
    options go in ``params`` under ``options={...}``.
    """
    options = dict(params.pop("options", None) or {})
    s = resolve_sampler(sampler, params)
    adapter = adapter_for(target)
    if isinstance(target, str):
        target = adapter.default_target()
    active = ActivePatch(s, adapter, options)
    installed: list[_Slot] = []
    with _LOCK:
        try:
            for point in adapter.patch_points(target):
                installed.append(_install(point, active))
        except BaseException:
            for slot in reversed(installed):
                _uninstall(slot, active)
            raise
    try:
        yield active
    finally:
        with _LOCK:
            for slot in reversed(installed):
                _uninstall(slot, active)
