"""Runs inside an upstream process patched by ``stomax patch`` or ``stomax run``.

``activate(globals())`` is what the marked line in a patched module calls; it reads the
settings (``$STOMAX_PATCH`` from ``stomax run``, else ``.stomax-patch/state.json`` in the
checkout) and enters :func:`stomax.use` on the adapter's class for the rest of the process.
"""
from __future__ import annotations

import atexit
import contextlib
import importlib.abc
import importlib.util
import json
import os
import sys
from pathlib import Path

#: the patched process's block: the adapter's runtime shims and its use() context, entered once
#: and closed when the process exits
_PROCESS = contextlib.ExitStack()
atexit.register(_PROCESS.close)
_PREPARED: set = set()  # adapters whose runtime is entered in this process


def _prepare(adapter) -> None:
    if adapter.name not in _PREPARED:
        _PREPARED.add(adapter.name)
        _PROCESS.enter_context(adapter.shims())


def prepare(module_file: str | None) -> None:
    """First line of a patched module: enter the adapter's runtime shims (CPU workarounds,
    import stand-ins) before the module's own imports, for the life of the process."""
    config = _find_config(module_file)
    if config is None:
        return
    from .plugins import get_adapter

    _prepare(get_adapter(config["repo"]))


def _find_config(module_file: str | None) -> dict | None:
    env = os.environ.get("STOMAX_PATCH")
    if env:
        return json.loads(env)
    if not module_file:
        return None
    from .checkout import STATE_DIR, STATE_FILE

    for parent in Path(module_file).resolve().parents:
        f = parent / STATE_DIR / STATE_FILE
        if f.is_file():
            return json.loads(f.read_text())["config"]
    return None


def activate(module_globals: dict) -> None:
    """Patch the adapter's class defined in ``module_globals`` with the configured sampler."""
    config = _find_config(module_globals.get("__file__"))
    if config is None:
        print("stomax: patch line found but no settings (.stomax-patch/state.json); "
              "running the native sampler", file=sys.stderr)
        return
    from .plugins import get_adapter

    adapter = get_adapter(config["repo"])
    _prepare(adapter)
    cls = module_globals.get(adapter.patch_class)
    if cls is None:
        from .errors import PatchError

        raise PatchError(f"stomax: {module_globals.get('__name__')} defines no {adapter.patch_class}")
    from .patching import use

    _PROCESS.enter_context(use(cls, config["sampler"], **config.get("params", {}),
                               options=config.get("options", {}), all_threads=True))
    banner = (f"stomax: {adapter.name} {adapter.patch_class} samples with {config['label']}"
              + (f" options={config['options']}" if config.get("options") else ""))
    if not os.environ.get("STOMAX_QUIET"):
        print(banner, file=sys.stderr)
    _record_in_run_logs(adapter, banner, config)


def _record_in_run_logs(adapter, banner: str, config: dict) -> None:
    """At exit, append the banner to the upstream's own run log (e.g. EDM's
    ``MODEL_PATH/eval_log.txt``) when this process wrote it, so the log says which sampler
    produced its numbers."""
    import time

    started = time.time()
    argv = list(sys.argv)

    def append():
        for option, name in adapter.run_logs:
            if option not in argv[:-1]:
                continue
            log = Path(argv[argv.index(option) + 1]) / name
            try:
                if log.is_file() and log.stat().st_mtime >= started - 1:
                    with open(log, "a", encoding="utf-8") as fh:
                        fh.write(f"{banner} (stomax {config.get('stomax_version')}, "
                                 f"sampler config {json.dumps(config.get('params', {}))})\n")
            except OSError:
                pass  # a record is a courtesy: never fail the user's run over it

    atexit.register(append)


class _PatchOnImport(importlib.abc.MetaPathFinder):
    """Calls :func:`activate` right after the adapter's module has been executed."""

    def __init__(self, module: str):
        self.module = module

    def find_spec(self, fullname, path=None, target=None):
        if fullname != self.module and not fullname.endswith("." + self.module):
            return None
        for finder in sys.meta_path:
            if finder is self or not hasattr(finder, "find_spec"):
                continue
            spec = finder.find_spec(fullname, path, target)
            if spec is not None and spec.loader is not None:
                loader = spec.loader
                original_exec = loader.exec_module

                def exec_module(module, _orig=original_exec):
                    _orig(module)
                    activate(vars(module))

                loader.exec_module = exec_module
                return spec
        return None


def install_import_hook() -> None:
    config = _find_config(None)
    if config is None:
        return
    from .plugins import get_adapter

    adapter = get_adapter(config["repo"])
    _prepare(adapter)  # before anything imports the upstream code
    sys.meta_path.insert(0, _PatchOnImport(adapter.module))


def chain_sitecustomize(our_file: str) -> None:
    """Import the next ``sitecustomize`` on ``sys.path`` (ours shadows it)."""
    ours = str(Path(our_file).resolve().parent)
    for entry in sys.path:
        try:
            if not entry or str(Path(entry).resolve()) == ours:
                continue
        except OSError:
            continue
        candidate = Path(entry) / "sitecustomize.py"
        if candidate.is_file():
            spec = importlib.util.spec_from_file_location("_stomax_chained_sitecustomize", candidate)
            if spec and spec.loader:
                spec.loader.exec_module(importlib.util.module_from_spec(spec))
            return
