"""The plugin manager: loads the entry-point group ``stomax`` and answers registry questions."""
from __future__ import annotations

import threading
from typing import TYPE_CHECKING

import pluggy

from . import hookspecs
from .errors import AdapterError, UnknownSamplerError

if TYPE_CHECKING:  # pragma: no cover
    from .adapter import Adapter
    from .samplers import SamplerSpec

_LOCK = threading.Lock()
_PM: pluggy.PluginManager | None = None
#: entry points that failed to import: name -> error message (shown by ``stomax adapters``)
load_errors: dict[str, str] = {}


def _load_entrypoints(pm: pluggy.PluginManager) -> None:
    """pluggy's ``load_setuptools_entrypoints``, one plugin at a time: a plugin that fails to
    import is recorded in :data:`load_errors` instead of breaking every other plugin."""
    from importlib import metadata

    load_errors.clear()
    for dist in list(metadata.distributions()):
        for ep in dist.entry_points:
            if ep.group != hookspecs.PROJECT or pm.get_plugin(ep.name) or pm.is_blocked(ep.name):
                continue
            try:
                plugin = ep.load()
            except Exception as exc:  # noqa: BLE001 - reported, not swallowed
                load_errors[ep.name] = f"{type(exc).__name__}: {exc}"
                continue
            pm.register(plugin, name=ep.name)


def get_plugin_manager(reload: bool = False) -> pluggy.PluginManager:
    """The process-wide plugin manager, with every installed ``stomax`` plugin loaded."""
    global _PM
    with _LOCK:
        if _PM is None or reload:
            pm = pluggy.PluginManager(hookspecs.PROJECT)
            pm.add_hookspecs(hookspecs)
            _load_entrypoints(pm)
            _load_env_plugins(pm)
            # Running from a source tree that was never pip-installed: the built-in samplers
            # must still exist (adapters come only through entry points).
            from . import samplers as builtin

            if not pm.is_registered(builtin):
                pm.register(builtin, name="samplers")
            _PM = pm
        return _PM


def _load_env_plugins(pm: pluggy.PluginManager) -> None:
    """Extra plugin modules named in ``$STOMAX_PLUGINS`` (comma-separated), like pytest's
    ``PYTEST_PLUGINS``: handy for a plugin that is not an installed package."""
    import importlib
    import os

    for name in filter(None, (n.strip() for n in os.environ.get("STOMAX_PLUGINS", "").split(","))):
        if pm.get_plugin(name) is not None:
            continue
        try:
            pm.register(importlib.import_module(name), name=name)
        except Exception as exc:  # noqa: BLE001 - reported by `stomax adapters`
            load_errors[name] = f"{type(exc).__name__}: {exc}"


def register(plugin, name: str | None = None) -> None:
    """Register a plugin object or module at run time (tests, notebooks)."""
    get_plugin_manager().register(plugin, name=name)


def unregister(plugin) -> None:
    get_plugin_manager().unregister(plugin)


def _plugin_name(pm, plugin_of_impl) -> str:
    return pm.get_name(plugin_of_impl) or repr(plugin_of_impl)


def sampler_specs() -> dict[str, "SamplerSpec"]:
    """Every sampler the loaded plugins provide, by name."""
    pm = get_plugin_manager()
    specs: dict[str, SamplerSpec] = {}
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
    pm = get_plugin_manager()
    found: dict[str, Adapter] = {}
    for impl in pm.hook.stomax_adapters.get_hookimpls():
        for adapter in impl.function() or []:
            if adapter.name in found and found[adapter.name] is not adapter:
                raise AdapterError(f"adapter name {adapter.name!r} is provided twice "
                                   f"(second by plugin {impl.plugin_name!r})")
            found[adapter.name] = adapter
    return found


def get_adapter(name: str) -> "Adapter":
    table = adapters()
    if name not in table:
        known = ", ".join(sorted(table)) or "none (is stomax installed with `pip install -e .`?)"
        raise AdapterError(f"no adapter named {name!r}; loaded adapters: {known}")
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
