"""Keep upstream chatter out of stomax's own output, for one block.

Upstream code prints while it is imported and built (EDM prints its whole noise schedule, old
sources raise ``SyntaxWarning`` when compiled, libraries warn).  :func:`upstream_output` sends
everything written to ``sys.stdout`` / ``sys.stderr`` and every warning raised inside its block
to a log file (appended, with a header naming the block), and restores all three on exit, also on
an exception.  stomax's own warnings (``StomaxWarning`` and its kin) still reach the terminal.  With ``fd=True`` the process's file descriptors 1 and 2 are redirected too, which
also catches output of C extensions and subprocesses.
"""
from __future__ import annotations

import contextlib
import datetime as _dt
import os
import sys
import warnings
from pathlib import Path
from typing import Iterator, TextIO


def _stamp() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


@contextlib.contextmanager
def upstream_output(log: str | os.PathLike | TextIO | None, what: str = "", *,
                    fd: bool = False) -> Iterator[TextIO | None]:
    """Within the block, stdout, stderr and warnings go to ``log`` (a path, appended, or an
    open text stream such as ``io.StringIO``); ``log=None`` leaves everything as it is.  Yields
    the stream written to (or None).  ``fd=True`` needs a real file."""
    if log is None:
        yield None
        return
    if hasattr(log, "write"):
        opened = contextlib.nullcontext(log)
    else:
        path = Path(log)
        path.parent.mkdir(parents=True, exist_ok=True)
        opened = open(path, "a", buffering=1, encoding="utf-8", errors="replace")
    with opened as fh:
        fh.write(f"--- {_stamp()} {what}\n".replace("  ", " "))
        saved_fds = []
        if fd:
            for stream, num in ((sys.stdout, 1), (sys.stderr, 2)):
                with contextlib.suppress(Exception):
                    stream.flush()
                saved_fds.append((num, os.dup(num)))
                os.dup2(fh.fileno(), num)

        terminal = sys.stderr
        own = warnings.showwarning

        def show(message, category, filename, lineno, file=None, line=None):
            if category.__module__.split(".")[0] == "stomax":  # stomax's own warnings stay visible
                own(message, category, filename, lineno, terminal, line)
                return
            fh.write(warnings.formatwarning(message, category, filename, lineno, line))

        try:
            with warnings.catch_warnings(), contextlib.redirect_stdout(fh), contextlib.redirect_stderr(fh):
                warnings.showwarning = show
                yield fh
        finally:
            with contextlib.suppress(Exception):
                fh.flush()
            for num, saved in saved_fds:
                os.dup2(saved, num)
                os.close(saved)
