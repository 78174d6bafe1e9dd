"""The plugin registry: one pluggy manager, the two entry-point groups loaded lazily.

* ``stomax.samplers`` is loaded the first time a sampler or the ``step`` hook is needed,
  ``stomax.adapters`` the first time an adapter or ``predict_eps`` / ``schedule`` is needed
  (so ``stomax.sampler("stomax")`` imports no adapter).
* An adapter entry point may name an :class:`~stomax.adapter.Adapter` instance or class, or a
  module with ``@hookimpl`` functions (a ``stomax_adapters`` hook, or a module-level
  ``ADAPTER``).  An adapter object is registered through :class:`AdapterPlugin`, which answers
  ``predict_eps`` / ``schedule`` for the models the adapter claims and ``None`` for the others:
  adapters write plain methods, no hook boilerplate.
* After each group is loaded, ``check_pending()`` rejects hook implementations with a name no
  hook spec has (a typo would otherwise be ignored silently).
"""
from __future__ import annotations

import threading
from importlib import metadata
from typing import TYPE_CHECKING, Any

import pluggy

from . import hookspecs
from .errors import AdapterError, SamplerValueError, StomaxError, UnknownSamplerError, did_you_mean
from .hookspecs import hookimpl

if TYPE_CHECKING:  # pragma: no cover
    from .adapter import Adapter

_LOCK = threading.RLock()
_PM: pluggy.PluginManager | None = None
_LOADED: set[str] = set()
#: plugins that failed to load: name -> error message (shown by ``stomax adapters``)
load_errors: dict[str, str] = {}


class AdapterPlugin:
    """The pluggy face of one :class:`~stomax.adapter.Adapter`: its hooks, claim-checked."""

    def __init__(self, adapter: "Adapter"):
        self.adapter = adapter
        self._claims: dict[type, bool] = {}

    def _mine(self, model) -> bool:
        cls = type(model)
        hit = self._claims.get(cls)
        if hit is None:
            hit = self._claims[cls] = bool(self.adapter.claims(model))
        return hit

    @hookimpl
    def stomax_adapters(self):
        return [self.adapter]

    @hookimpl
    def predict_eps(self, model, x_t, t, context):
        return self.adapter.predict_eps(model, x_t, t, context) if self._mine(model) else None

    @hookimpl
    def schedule(self, model, t):
        return self.adapter.schedule(model, t) if self._mine(model) else None

    def __repr__(self) -> str:
        return f"<AdapterPlugin {self.adapter.name}>"


def _as_plugin(obj: Any):
    """What to register for an entry point's object: adapters get an :class:`AdapterPlugin`."""
    from .adapter import Adapter

    if isinstance(obj, type) and issubclass(obj, Adapter):
        obj = obj()
    if isinstance(obj, Adapter):
        return AdapterPlugin(obj)
    adapter = getattr(obj, "ADAPTER", None)
    if isinstance(adapter, Adapter) and not hasattr(obj, "stomax_adapters"):
        return AdapterPlugin(adapter)
    return obj


def register_object(pm: pluggy.PluginManager, obj: Any, name: str) -> None:
    """Register a module, adapter or plugin object under ``name`` and check its hook names."""
    plugin = _as_plugin(obj)
    if pm.get_plugin(name) is not None or pm.is_registered(plugin):
        return
    pm.register(plugin, name=name)
    try:
        pm.check_pending()
    except pluggy.PluginValidationError as exc:
        pm.unregister(plugin)
        raise AdapterError(f"plugin {name!r} implements a hook stomax does not have ({exc}); "
                           f"the hooks are: predict_eps, schedule, step, stomax_samplers, "
                           f"stomax_adapters") from None


#: pyproject.toml's ``[project.entry-points."stomax.samplers"] samplers = "stomax.builtin"``
_BUILTIN_SAMPLERS = metadata.EntryPoint("samplers", "stomax.builtin", hookspecs.SAMPLER_GROUP)


def _load_group(pm: pluggy.PluginManager, group: str) -> None:
    """One entry-point group, one plugin at a time: a plugin that fails to import is recorded
    in :data:`load_errors` instead of breaking the others."""
    for ep in metadata.entry_points(group=group):
        if pm.get_plugin(ep.name) is not None or pm.is_blocked(ep.name):
            continue
        try:
            register_object(pm, ep.load(), ep.name)
        except Exception as exc:  # noqa: BLE001 - reported by `stomax adapters`, not swallowed
            load_errors[ep.name] = f"{type(exc).__name__}: {exc}"


def _manager() -> pluggy.PluginManager:
    global _PM
    if _PM is None:
        pm = pluggy.PluginManager(hookspecs.PROJECT)
        pm.add_hookspecs(hookspecs)
        _PM = pm
    return _PM


def get_plugin_manager(*groups: str, reload: bool = False) -> pluggy.PluginManager:
    """The process-wide plugin manager with ``groups`` loaded (default: both)."""
    global _PM
    groups = groups or (hookspecs.SAMPLER_GROUP, hookspecs.ADAPTER_GROUP)
    with _LOCK:
        if reload:
            _PM = None
            _LOADED.clear()
            load_errors.clear()
        pm = _manager()
        for group in groups:
            if group in _LOADED:
                continue
            _LOADED.add(group)
            _load_group(pm, group)
            if group == hookspecs.SAMPLER_GROUP:
                # a source tree that was never pip-installed still has the built-in samplers: the
                # entry point pyproject.toml declares, loaded the same way (the registry imports no
                # plugin module itself, so the sampler types may use the registry)
                builtin = _BUILTIN_SAMPLERS.load()
                if not pm.is_registered(builtin):
                    register_object(pm, builtin, "samplers")
            _load_env_plugins(pm)
        return pm


def hooks():
    """The hook relay (``hooks().predict_eps(...)``) with every plugin loaded."""
    return get_plugin_manager().hook


def _load_env_plugins(pm: pluggy.PluginManager) -> None:
    """Extra plugin modules named in ``$STOMAX_PLUGINS`` (comma-separated), like pytest's
    ``PYTEST_PLUGINS``: handy for a plugin that is not an installed package."""
    import importlib
    import os

    for name in filter(None, (n.strip() for n in os.environ.get("STOMAX_PLUGINS", "").split(","))):
        if pm.get_plugin(name) is not None:
            continue
        try:
            register_object(pm, importlib.import_module(name), name)
        except Exception as exc:  # noqa: BLE001 - reported by `stomax adapters`
            load_errors[name] = f"{type(exc).__name__}: {exc}"


def register(plugin, name: str | None = None) -> None:
    """Register a plugin module, adapter or object at run time (tests, notebooks)."""
    with _LOCK:
        pm = get_plugin_manager()
        register_object(pm, plugin, name or getattr(plugin, "__name__", None) or repr(plugin))


def unregister(plugin) -> None:
    """Undo :func:`register` (an adapter registered as an object is found through its plugin)."""
    with _LOCK:
        pm = get_plugin_manager()
        for p in list(pm.get_plugins()):
            if p is plugin or getattr(p, "adapter", None) is plugin:
                pm.unregister(p)


def sampler_specs() -> dict[str, Any]:
    """Every sampler the loaded plugins provide: name -> :class:`stomax.samplers.SamplerSpec`."""
    pm = get_plugin_manager(hookspecs.SAMPLER_GROUP)
    specs: dict[str, Any] = {}
    owner: dict[str, str] = {}
    for impl in pm.hook.stomax_samplers.get_hookimpls():
        for spec in impl.function() or []:
            if spec.name in specs:
                raise UnknownSamplerError(
                    f"sampler name {spec.name!r} is provided twice, by plugins "
                    f"{owner[spec.name]!r} and {impl.plugin_name!r}; uninstall one")
            specs[spec.name] = spec
            owner[spec.name] = impl.plugin_name
    return specs


def adapters() -> dict[str, "Adapter"]:
    """Every adapter the loaded plugins provide, by name."""
    pm = get_plugin_manager(hookspecs.ADAPTER_GROUP)
    found: dict[str, Adapter] = {}
    for impl in pm.hook.stomax_adapters.get_hookimpls():
        for adapter in impl.function() or []:
            if adapter.name in found and found[adapter.name] is not adapter:
                raise AdapterError(f"adapter name {adapter.name!r} is provided twice "
                                   f"(second by plugin {impl.plugin_name!r})")
            found[adapter.name] = adapter
    return found


def adapter_names() -> list[str]:
    """The names the CLI offers for ``--repo`` / ``--model NAME:PATH``."""
    return sorted(adapters())


def get_adapter(name: str) -> "Adapter":
    table = adapters()
    if name not in table:
        known = ", ".join(sorted(table)) or "none (is stomax installed with `pip install -e .`?)"
        extra = "".join(f"; plugin {n!r} failed to load: {e}" for n, e in sorted(load_errors.items()))
        raise AdapterError(f"no adapter named {name!r}; loaded adapters: {known}{extra}")
    return table[name]


def adapter_for(target) -> "Adapter":
    """The adapter that claims ``target`` (an upstream model instance or class, or a name)."""
    if isinstance(target, str):
        return get_adapter(target)
    table = adapters()
    for adapter in table.values():
        if adapter.claims(target):
            return adapter
    what = target.__name__ if isinstance(target, type) else type(target).__name__
    raise AdapterError(
        f"no loaded adapter recognises {what!r}; loaded adapters: {', '.join(sorted(table)) or 'none'}. "
        "Pass an upstream model instance or class (e.g. EDM's EnVariationalDiffusion) or an adapter name.")


def make_sampler(name: str = "stomax", /, **params) -> Any:
    """:func:`stomax.sampler`: the sampler ``name`` of a loaded plugin, built from ``params``."""
    if not isinstance(name, str):
        raise UnknownSamplerError(f"a sampler name must be a string, got {type(name).__name__} {name!r}")
    specs = sampler_specs()
    if name not in specs:
        raise UnknownSamplerError(f"unknown sampler {name!r}; known samplers: {', '.join(sorted(specs))}")
    spec = specs[name]
    moved = sorted({"rng", "seed"} & set(params))
    if moved:
        raise SamplerValueError(f"{', '.join(moved)} belong(s) to the noise source, not the sampler: pass "
                                "them to stomax.use(model, sampler, rng=..., seed=...) or to "
                                "sample_molecules(..., rng=..., seed=...)")
    unknown = sorted(set(params) - set(spec.params)) if spec.params else []
    if unknown:
        raise SamplerValueError(f"sampler {name!r} takes no parameter {', '.join(unknown)}"
                                f"{did_you_mean(unknown, spec.params)}; its parameters are: {', '.join(spec.params)}")
    return spec.factory(**params)


__all__ = ["AdapterPlugin", "StomaxError", "adapter_for", "adapter_names", "adapters", "get_adapter",
           "get_plugin_manager", "hooks", "load_errors", "make_sampler", "register", "register_object",
           "sampler_specs", "unregister"]

