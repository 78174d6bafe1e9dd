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
            except BaseException:
                sys.modules.pop(name, None)
                raise
    else:
        try:
            module = importlib.import_module(spec)
        except ImportError as exc:
            raise BenchConfigError(f"--plugin {spec}: {exc}") from exc
    from ..plugins import register_object

    register_object(get_plugin_manager(), module, f"bench-plugin:{spec}")
    return module
