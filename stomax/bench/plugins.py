"""``--plugin``: load an extra stomax plugin (an adapter or sampler not installed as an entry
point) from a module name or a ``.py`` file, in the driver and in every worker."""
from __future__ import annotations

import hashlib
import importlib
import importlib.util
import sys
from pathlib import Path

from .grid import BenchConfigError


def _module_name_for(path: Path) -> str:
    digest = hashlib.sha256(str(path).encode()).hexdigest()[:8]
    return f"stomax_bench_plugin_{path.stem}_{digest}"


def _failed(spec: str, exc: BaseException) -> str:
    """One line: the plugin, where in it the error was raised, the error, the fix."""
    import traceback

    where = ""
    if isinstance(exc, SyntaxError) and exc.filename:
        where = f" at {exc.filename}:{exc.lineno}"
    else:
        frames = traceback.extract_tb(exc.__traceback__)
        own = [f for f in frames if "importlib" not in f.filename]
        if own:
            where = f" at {own[-1].filename}:{own[-1].lineno}"
    return (f"--plugin {spec}: importing it raised {type(exc).__name__}: {exc}{where}; fix the "
            "plugin or leave out --plugin")


def import_plugin(spec: str):
    """Import ``spec`` (``pkg.module`` or ``path/to/file.py``) and register it with the stomax
    plugin manager (once).  Returns the module."""
    from ..plugins import get_plugin_manager

    path = Path(spec).expanduser()
    if spec.endswith(".py") or path.exists():
        path = path.resolve()
        if not path.is_file():
            raise BenchConfigError(f"--plugin {spec}: no such file")
        name = _module_name_for(path)
        module = sys.modules.get(name)
        if module is None:
            mspec = importlib.util.spec_from_file_location(name, path)
            if mspec is None or mspec.loader is None:
                raise BenchConfigError(f"--plugin {spec}: cannot import this file")
            module = importlib.util.module_from_spec(mspec)
            sys.modules[name] = module
            try:
                mspec.loader.exec_module(module)
            except (Exception, SystemExit) as exc:  # a plugin's sys.exit() must not end stomax silently
                sys.modules.pop(name, None)
                raise BenchConfigError(_failed(spec, exc)) from exc
            except BaseException:
                sys.modules.pop(name, None)
                raise
    else:
        try:
            module = importlib.import_module(spec)
        except ModuleNotFoundError as exc:
            if exc.name and spec.split(".")[0] == exc.name.split(".")[0]:
                raise BenchConfigError(f"--plugin {spec}: no module named {exc.name!r}; give an "
                                       "importable module name or a path to a .py file") from exc
            raise BenchConfigError(_failed(spec, exc)) from exc
        except (Exception, SystemExit) as exc:
            raise BenchConfigError(_failed(spec, exc)) from exc
    from ..plugins import register_object

    _check_declarations(spec, module)
    register_object(get_plugin_manager(), module, f"bench-plugin:{spec}")
    return module


def _check_declarations(spec: str, module) -> None:
    """``stomax_adapters()`` / ``stomax_samplers()`` of a plugin must return a list of named
    objects; check it before registering, so a broken plugin is named here and breaks nothing
    else."""
    for hook, what in (("stomax_adapters", "adapters"), ("stomax_samplers", "sampler specs")):
        fn = getattr(module, hook, None)
        if not callable(fn):
            continue
        try:
            items = fn() or []
            items = list(items)
        except Exception as exc:  # noqa: BLE001 - a plugin's own bug
            raise BenchConfigError(_failed(spec, exc).replace("importing it", f"its {hook}()")) from exc
        bad = [x for x in items if not isinstance(getattr(x, "name", None), str)]
        if bad:
            raise BenchConfigError(f"--plugin {spec}: {hook}() must return a list of {what} (objects with a "
                                   f"name), got {type(bad[0]).__name__}; fix the plugin or leave out --plugin")
