"""Helpers of the hardening catalogue (tests/test_hardening_*.py): run a command as a user would
and check that a refusal is one clear line; real read-only and full folders."""
from __future__ import annotations

import contextlib
import os
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from stomax.cli import cli

REPO = Path(__file__).resolve().parents[1]
FIX = Path(__file__).with_name("fixtures")
FAKE = str(Path(__file__).with_name("test_bench_fakes.py"))


def run(*args, env=None):
    """``stomax ARGS`` in this process (the real command group, errors handled as in a shell)."""
    return CliRunner().invoke(cli, [str(a) for a in args], env=env)


def error_lines(res) -> list[str]:
    return [ln for ln in res.output.splitlines() if ln.startswith("Error:")]


def assert_refused(res, *needles: str):
    """A refusal: exit code != 0, no traceback, exactly one 'Error:' line, naming each needle."""
    out = res.output
    assert res.exit_code != 0, f"exit 0 for bad input:\n{out}"
    assert isinstance(res.exception, SystemExit) or res.exception is None, \
        f"unhandled {type(res.exception).__name__}: {res.exception}\n{out}"
    assert "Traceback" not in out, out
    lines = error_lines(res)
    assert len(lines) == 1, f"expected one 'Error:' line, got:\n{out}"
    for n in needles:
        assert str(n) in lines[0], f"{n!r} not in {lines[0]!r}"
    return lines[0]


def assert_ok(res):
    assert res.exit_code == 0, res.output + repr(res.exception)
    assert "Traceback" not in res.output
    return res


def stomax_subprocess(*args, timeout=120, env=None, **kw):
    """The console command in a fresh process (for faults that need one: FIFOs, signals)."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
           **(env or {})}
    return subprocess.run([sys.executable, "-c", "from stomax.cli import main; main()", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout, env=env, **kw)


# ------------------------------------------------------------------ real file-system faults

def _can_mount() -> bool:
    return os.geteuid() == 0 and shutil.which("mount") is not None


@contextlib.contextmanager
def tmpfs(path: Path, *opts: str):
    """A real tmpfs at ``path`` (root only); skipped, with the reason, where it cannot be mounted."""
    path.mkdir(parents=True, exist_ok=True)
    if not _can_mount():
        pytest.skip("needs root to mount a small tmpfs (a real full / read-only file system)")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", ",".join(opts or ("size=1m",)), "tmpfs", str(path)],
                       capture_output=True, text=True)
    if r.returncode:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


@contextlib.contextmanager
def read_only_dir(path: Path):
    """A folder nothing can be written to: a read-only tmpfs as root, else chmod 0555."""
    if _can_mount():
        with tmpfs(path, "ro", "size=64k") as p:
            yield p
        return
    path.mkdir(parents=True, exist_ok=True)
    path.chmod(0o555)
    try:
        if os.access(path, os.W_OK):
            pytest.skip("cannot make a read-only folder here")
        yield path
    finally:
        path.chmod(0o755)


def remount(path: Path, *opts: str) -> None:
    subprocess.run(["mount", "-o", ",".join(("remount",) + opts), str(path)], check=True)


def temporaries(root: Path) -> list[Path]:
    """Temporary files stomax (this or an older version) left under ``root``."""
    return [p for p in root.rglob("*") if ".stomax-tmp-" in p.name or p.name.endswith((".tmp", ".tmp.npz"))]


def break_deflate(path: Path) -> Path:
    """Break the deflate stream of the first member of a compressed .npz (reading raises zlib.error)."""
    b = bytearray(path.read_bytes())
    fn_len, ex_len = struct.unpack("<HH", b[26:30])
    b[30 + fn_len + ex_len:30 + fn_len + ex_len + 3] = b"\xff\xff\xff"
    path.write_bytes(bytes(b))
    return path


def unregister_plugins():
    """Take out the modules --plugin registered in this process."""
    from stomax.plugins import get_plugin_manager

    pm = get_plugin_manager()
    for name, plugin in list(pm.list_name_plugin()):
        if name and name.startswith("bench-plugin:"):
            pm.unregister(plugin)


@pytest.fixture(autouse=True)
def unregister_bench_plugins():
    """After each test (import this fixture into a test module to use it)."""
    yield
    unregister_plugins()
