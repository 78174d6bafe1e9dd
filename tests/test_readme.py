"""Every Python block of the README runs as written (each in a fresh interpreter, in a temporary
folder).  A block whose first line is ``# needs: STOMAX_<NAME>_REPO`` runs when that variable
names an upstream checkout."""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parent.parent / "README.md"


def python_blocks() -> list[tuple[int, str]]:
    text = README.read_text()
    return [(text[:m.start()].count("\n") + 1, m.group(1))
            for m in re.finditer(r"^```python\n(.*?)^```", text, re.S | re.M)]


def test_the_readme_has_python_blocks():
    assert len(python_blocks()) >= 3


@pytest.mark.slow
@pytest.mark.parametrize("line,code", python_blocks(), ids=[f"line{n}" for n, _ in python_blocks()])
def test_readme_python_block_runs_as_written(line, code, tmp_path):
    need = re.match(r"# needs: (STOMAX_\w+_REPO)", code)
    if need and not os.environ.get(need.group(1)):
        pytest.skip(f"README line {line}: needs {need.group(1)}")
    (tmp_path / "snippet.py").write_text(code)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(README.parent), os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, "snippet.py"], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, f"README line {line}:\n{out.stderr[-3000:]}"
