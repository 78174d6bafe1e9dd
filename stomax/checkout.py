"""``stomax patch / unpatch / status / run``: make an upstream checkout's own scripts sample
with a stomax sampler.

``patch`` appends one marked import line to the adapter's module file (e.g. EDM's
``equivariant_diffusion/en_diffusion.py``) and keeps the original bytes and the settings in
``CHECKOUT/.stomax-patch/``.  When the upstream module is imported, that line calls
:func:`stomax.autopatch.activate`, which patches the class in memory with :func:`stomax.use`.
``unpatch`` writes the original bytes back (the checkout is byte-identical again, ``git
status`` clean) and removes ``.stomax-patch/``.  ``run`` does the same for one command through
an import hook on ``PYTHONPATH`` and touches nothing on disk.

Every failure (not the repository, already patched, patch point gone, file edited since) is
a :class:`~stomax.errors.PatchError` raised before anything is written.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from . import __version__
from ._io import sha256_bytes, write_bytes_atomic
from .errors import PatchError
from .params import split_sampler_params
from .plugins import get_adapter

STATE_DIR = ".stomax-patch"
STATE_FILE = "state.json"
ENV_CONFIG = "STOMAX_PATCH"
BEGIN = "# >>> stomax patch >>> (remove with `stomax unpatch`; do not edit)"
END = "# <<< stomax patch <<<"
HOOK_LINE = "import stomax.autopatch as _stomax_autopatch; _stomax_autopatch.activate(globals())"
#: enters the adapter's runtime shims (CPU workarounds, stand-ins) before the module's imports
PREPARE_LINE = "import stomax.autopatch as _stomax_autopatch; _stomax_autopatch.prepare(__file__)  # stomax patch"


_atomic_write = write_bytes_atomic


def make_config(repo: str, sampler: str, params: dict[str, Any]) -> dict[str, Any]:
    """Validate ``sampler`` + ``params`` for adapter ``repo`` and return the JSON config."""
    import stomax

    adapter = get_adapter(repo)
    s_params, options = split_sampler_params(sampler, params, adapter)
    s = stomax.sampler(sampler, **s_params)  # raises on bad names / values before any write
    options = adapter.check_options(options)
    return {"repo": adapter.name, "sampler": sampler, "params": s_params, "options": options,
            "label": s.label(), "stomax_version": __version__}


def _first_statement_line(source: bytes) -> int:
    """0-based line index of the first statement after the docstring and ``__future__`` imports."""
    import ast

    try:
        tree = ast.parse(source)
    except SyntaxError as exc:
        raise PatchError(f"cannot parse the file to patch: {exc}") from None
    for node in tree.body:
        is_doc = isinstance(node, ast.Expr) and isinstance(getattr(node, "value", None), ast.Constant) \
            and isinstance(node.value.value, str) and node is tree.body[0]
        is_future = isinstance(node, ast.ImportFrom) and node.module == "__future__"
        if not (is_doc or is_future):
            return node.lineno - 1 if not getattr(node, "decorator_list", None) else node.decorator_list[0].lineno - 1
    return len(source.splitlines())


def patched_source(original: bytes) -> bytes:
    """The original bytes with the prepare line before the first statement and the activate
    block at the end; :func:`unpatch` restores the original from the backup, not by editing."""
    lines = original.splitlines(keepends=True)
    at = _first_statement_line(original)
    newline = b"\r\n" if lines and lines[0].endswith(b"\r\n") else b"\n"
    lines.insert(at, PREPARE_LINE.encode() + newline)
    body = b"".join(lines)
    sep = b"" if body.endswith(b"\n") or not body else b"\n"
    return body + sep + f"\n{BEGIN}\n{HOOK_LINE}\n{END}\n".encode()


@dataclass
class PatchState:
    root: Path
    config: dict[str, Any]
    module_file: str
    original_sha256: str
    patched_sha256: str

    @property
    def backup(self) -> Path:
        return self.root / STATE_DIR / "original" / self.module_file


def read_state(root: Path) -> PatchState | None:
    f = Path(root) / STATE_DIR / STATE_FILE
    if not f.is_file():
        return None
    try:
        d = json.loads(f.read_text())
        return PatchState(Path(root), d["config"], d["module_file"], d["original_sha256"], d["patched_sha256"])
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise PatchError(f"{f} is damaged ({type(exc).__name__}: {exc}); restore the patched file "
                         f"from {Path(root) / STATE_DIR / 'original'} by hand or with git") from None


def patch(repo: str, path, sampler: str, params: dict[str, Any] | None = None) -> PatchState:
    """Patch the checkout at ``path`` so its scripts sample with ``sampler``."""
    adapter = get_adapter(repo)
    config = make_config(repo, sampler, params or {})  # bad names / values: before anything else
    root = adapter.verify_checkout(Path(path))
    existing = read_state(root)
    if existing is not None:
        raise PatchError(f"{root} is already patched ({existing.config['repo']}: {existing.config['label']}); "
                         f"run `stomax unpatch --path {root}` first")
    target = root / adapter.module_file
    original = target.read_bytes()
    if BEGIN.encode() in original:
        raise PatchError(f"{target} already holds a stomax patch block but {root / STATE_DIR} is missing; "
                         f"restore the file with `git checkout -- {adapter.module_file}`")
    new = patched_source(original)
    state = PatchState(root, config, adapter.module_file, sha256_bytes(original), sha256_bytes(new))
    state.backup.parent.mkdir(parents=True, exist_ok=True)
    _atomic_write(state.backup, original)
    _atomic_write(root / STATE_DIR / STATE_FILE, json.dumps({
        "config": config, "module_file": adapter.module_file,
        "original_sha256": state.original_sha256, "patched_sha256": state.patched_sha256,
    }, indent=2).encode())
    try:
        _atomic_write(target, new, mode=target.stat().st_mode & 0o7777)
    except BaseException:
        shutil.rmtree(root / STATE_DIR, ignore_errors=True)
        raise
    return state


def unpatch(path, force: bool = False) -> PatchState:
    """Restore the checkout byte for byte.  ``force`` restores even if the file was edited."""
    root = Path(path).expanduser().resolve()
    state = read_state(root)
    if state is None:
        raise PatchError(f"{root} is not patched by stomax (no {STATE_DIR}/{STATE_FILE}); nothing to undo")
    target = root / state.module_file
    current = target.read_bytes() if target.exists() else b""
    if sha256_bytes(current) != state.patched_sha256 and not force:
        raise PatchError(f"{target} changed since `stomax patch`; your edits would be lost. "
                         f"Re-run with --force to restore the original (the edited file is kept as "
                         f"{target.name}.stomax-edited), or restore it yourself from {state.backup}")
    if not state.backup.is_file():
        raise PatchError(f"the backup {state.backup} is missing, so stomax cannot restore "
                         f"{state.module_file}; restore it with `git -C {root} checkout -- {state.module_file}` "
                         f"and remove {root / STATE_DIR}")
    original = state.backup.read_bytes()
    if sha256_bytes(original) != state.original_sha256:
        raise PatchError(f"the backup {state.backup} is damaged; restore {state.module_file} with git")
    if sha256_bytes(current) != state.patched_sha256 and current:
        shutil.copy2(target, target.with_name(target.name + ".stomax-edited"))
    mode = target.stat().st_mode & 0o7777 if target.exists() else None
    _atomic_write(target, original, mode=mode)
    shutil.rmtree(root / STATE_DIR)
    return state


def status(path) -> dict[str, Any]:
    """What is active in the checkout at ``path``."""
    root = Path(path).expanduser().resolve()
    state = read_state(root)
    if state is None:
        return {"path": str(root), "patched": False}
    target = root / state.module_file
    intact = target.exists() and sha256_bytes(target.read_bytes()) == state.patched_sha256
    return {"path": str(root), "patched": True, "repo": state.config["repo"],
            "sampler": state.config["label"], "params": state.config["params"],
            "options": state.config["options"], "module_file": state.module_file,
            "intact": intact, "stomax_version": state.config.get("stomax_version")}


_SITECUSTOMIZE = '''\
# written by `stomax run`; lives in a temporary directory, never in the checkout
import stomax.autopatch as _stomax_autopatch
_stomax_autopatch.install_import_hook()
_stomax_autopatch.chain_sitecustomize(__file__)
'''


def run(repo: str, sampler: str, params: dict[str, Any] | None, command: Sequence[str],
        cwd=None) -> int:
    """Run ``command`` with ``repo``'s module patched in memory; return its exit code."""
    if not command:
        raise PatchError("stomax run needs a command after `--`, e.g. "
                         "`stomax run --repo edm --sampler stomax -- python eval_analyze.py ...`")
    config = make_config(repo, sampler, params or {})
    with tempfile.TemporaryDirectory(prefix="stomax-run-") as tmp:
        Path(tmp, "sitecustomize.py").write_text(_SITECUSTOMIZE)
        env = dict(os.environ)
        env[ENV_CONFIG] = json.dumps(config)
        env["PYTHONPATH"] = os.pathsep.join([tmp] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
        cmd = list(command)
        if cmd[0] in ("python", "python3"):
            cmd[0] = sys.executable
        try:
            return subprocess.call(cmd, env=env, cwd=cwd)
        except FileNotFoundError:
            raise PatchError(f"command not found: {cmd[0]!r}") from None
