"""File output shared by every stomax command: atomic writes, recognisable temporary files,
damaged files set aside, and one-line messages for the environment's faults.

* :func:`atomic_path` yields a temporary path next to the target, named
  ``.<name>.stomax-tmp-<pid>-<random><suffix>``; on success the file is flushed, fsynced and
  moved onto the target with :func:`os.replace` (readers see the old file or the new one, never
  half of one), on failure it is removed.  The new file gets the permissions of the file it
  replaces, or the user's umask for a new one (never ``mkstemp``'s 0600).
* :func:`clean_temporaries` removes temporary files a killed writer left behind (those of dead
  processes, or all of them when the caller holds the folder's lock).
* :func:`set_aside` renames a damaged file to ``<name>.damaged-<UTC time>``.
* A failed write raises :class:`stomax.errors.OutputError` naming the path and the fix
  (read-only folder, full disk, ...); :func:`os_error_message` words any other ``OSError``.
"""
from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import hashlib
import json
import os
import re
import secrets
import time
import tokenize
import zipfile
import zlib
from pathlib import Path
from typing import Any, Iterator

from .errors import OutputError

#: what reading a damaged .npz can raise: a broken zip or deflate stream, a truncated member,
#: and an .npy header with corrupt bytes (numpy parses it as a Python literal: TokenError,
#: SyntaxError)
NPZ_READ_ERRORS = (zipfile.BadZipFile, zlib.error, OSError, ValueError, EOFError, KeyError,
                   tokenize.TokenError, SyntaxError)

TMP_TAG = ".stomax-tmp-"
#: ``.<name>.stomax-tmp-<pid>-<hex><suffix>``
_TMP_RE = re.compile(r"^\..+\.stomax-tmp-(\d+)-[0-9a-f]+")
#: temporary files older than this are stale even if their pid is alive again (pid reuse)
STALE_SECONDS = 24 * 3600

_FIXES = {
    errno.EACCES: "the folder is not writable: fix its permissions or write somewhere else",
    errno.EPERM: "the folder is not writable: fix its permissions or write somewhere else",
    errno.EROFS: "the file system is read-only: write somewhere else",
    errno.ENOSPC: "the disk is full: free some space or write somewhere else",
    errno.EDQUOT: "the disk quota is exhausted: free some space or write somewhere else",
    errno.ENOENT: "a folder on the way does not exist: create it or fix the path",
    errno.ENOTDIR: "a part of the path is a file, not a folder: fix the path",
    errno.EISDIR: "the path is a folder: name a file",
    errno.EFBIG: "the file is too large for this file system: write somewhere else",
}


def os_error_message(exc: OSError, action: str = "write", path=None) -> str:
    """``cannot write PATH: <reason>; <fix>`` for an ``OSError`` (one line)."""
    where = path if path is not None else (exc.filename if exc.filename is not None else "?")
    reason = exc.strerror or str(exc) or type(exc).__name__
    fix = _FIXES.get(exc.errno)
    return f"cannot {action} {where}: {reason}" + (f"; {fix}" if fix else "")


def temp_name(path: Path, suffix: str = "") -> Path:
    """The temporary name :func:`atomic_path` uses for ``path`` (recognisable, unique)."""
    return path.parent / f".{path.name}{TMP_TAG}{os.getpid()}-{secrets.token_hex(4)}{suffix}"


def error_line(exc: BaseException) -> str:
    """The one line a command prints for a stomax error or an environment fault (``OSError``)."""
    from .errors import StomaxError

    if isinstance(exc, OSError) and not isinstance(exc, StomaxError) and exc.errno is not None:
        return os_error_message(exc, "access")
    return str(exc)


def _fsync_dir(folder: Path) -> None:
    with contextlib.suppress(OSError):
        dfd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)


@contextlib.contextmanager
def atomic_path(path, suffix: str = "", mode: int | None = None) -> Iterator[Path]:
    """Yield a temporary path next to ``path`` (ending in ``suffix``, e.g. ``.npz`` for numpy);
    after the block it is fsynced and moved onto ``path``; on any failure it is removed and an
    ``OSError`` becomes an :class:`~stomax.errors.OutputError` naming ``path`` and the fix.
    ``mode``: the file's permissions (default: those of the file replaced, else the umask's)."""
    path = Path(path)
    tmp = temp_name(path, suffix)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        if mode is None:
            with contextlib.suppress(OSError):
                mode = path.stat().st_mode & 0o7777
        # 0o666 through the umask, as open() would create it (mkstemp would give 0600)
        os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        if mode is not None:
            os.chmod(tmp, mode)
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except OSError as exc:
        if isinstance(exc, OutputError):
            raise
        raise OutputError(os_error_message(exc, "write", path)) from exc
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()


def write_bytes_atomic(path, data: bytes, mode: int | None = None) -> None:
    with atomic_path(path, mode=mode) as tmp:
        tmp.write_bytes(data)


def write_text_atomic(path, text: str, mode: int | None = None) -> None:
    with atomic_path(path, mode=mode) as tmp:
        tmp.write_text(text)


def write_json_atomic(path, obj: Any, **kw) -> None:
    """JSON (indented, sorted keys, no NaN) written atomically."""
    kw = {"indent": 2, "sort_keys": True, "allow_nan": False, **kw}
    write_text_atomic(path, json.dumps(obj, **kw) + "\n")


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # exists, owned by someone else
        return True
    return True


def is_temporary(p: Path) -> bool:
    return _TMP_RE.match(p.name) is not None


def clean_temporaries(folder, recursive: bool = False, all_pids: bool = False) -> list[Path]:
    """Remove the temporary files of :func:`atomic_path` that a killed writer left in
    ``folder``: those whose process is gone or that are older than a day (``all_pids``: every
    one, for a caller that holds the folder's lock).  Returns the removed paths."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    removed = []
    it = folder.rglob(f".*{TMP_TAG}*") if recursive else folder.glob(f".*{TMP_TAG}*")
    now = time.time()
    for p in it:
        m = _TMP_RE.match(p.name)
        if m is None:
            continue
        try:
            stale = all_pids or not _pid_alive(int(m.group(1))) or now - p.stat().st_mtime > STALE_SECONDS
            if stale:
                p.unlink()
                removed.append(p)
        except OSError:
            continue
    return removed


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def utc_stamp() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")


def set_aside(path, stamp: str | None = None) -> Path | None:
    """Rename ``path`` to ``<path>.damaged-<UTC time>`` (kept for inspection, never counted);
    returns the new path, or None when there was no such file."""
    path = Path(path)
    if not path.exists():
        return None
    target = path.with_name(f"{path.name}.damaged-{stamp or utc_stamp()}")
    k = 1
    while target.exists():
        target = path.with_name(f"{path.name}.damaged-{stamp or utc_stamp()}-{k}")
        k += 1
    try:
        os.replace(path, target)
    except OSError as exc:
        raise OutputError(os_error_message(exc, "set aside", path)) from exc
    return target


def require_writable_folder(path, what: str) -> None:
    """Refuse early (before any long work) when the folder of output file ``path`` is missing or
    not writable.  ``what`` names the option, e.g. ``--molecules``."""
    folder = Path(path).expanduser().parent
    if not folder.is_dir():
        raise OutputError(f"{what} {path}: the folder {folder} does not exist; create it or "
                          "choose another path")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(f"{what} {path}: the folder {folder} is not writable; fix its "
                          "permissions or choose another path")
