"""Small file helpers used across stomax (one place each)."""
from __future__ import annotations

import hashlib
from pathlib import Path


def sha256_file(path) -> str | None:
    """The sha256 hex digest of a file's bytes (read in 1 MiB chunks), or None if it is no file."""
    p = Path(path)
    if not p.is_file():
        return None
    h = hashlib.sha256()
    with open(p, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
