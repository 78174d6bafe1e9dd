"""stomax._log.upstream_output: upstream chatter to a file for one block, everything restored."""
from __future__ import annotations

import sys
import warnings

import pytest

from stomax._log import upstream_output
from stomax.errors import StomaxWarning


def test_block_output_goes_to_the_log_and_is_restored(tmp_path, capsys):
    log = tmp_path / "up.log"
    out, err, show = sys.stdout, sys.stderr, warnings.showwarning
    with pytest.warns(StomaxWarning, match="stomax speaks"):  # stomax's own warnings stay visible
        with upstream_output(log, "loading X"):
            print("schedule dump")
            sys.stderr.write("on stderr\n")
            warnings.warn("old code", SyntaxWarning)
            warnings.warn("stomax speaks", StomaxWarning)
    assert (sys.stdout, sys.stderr, warnings.showwarning) == (out, err, show)
    print("after")
    cap = capsys.readouterr()
    assert cap.out == "after\n" and "old code" not in cap.err and "on stderr" not in cap.err
    text = log.read_text()
    assert "loading X" in text and "schedule dump" in text and "on stderr" in text and "SyntaxWarning" in text
    assert "stomax speaks" not in text


def test_restored_after_an_exception_and_appends(tmp_path):
    log = tmp_path / "up.log"
    out = sys.stdout
    with pytest.raises(RuntimeError):
        with upstream_output(log, "first"):
            print("one")
            raise RuntimeError("boom")
    assert sys.stdout is out
    with upstream_output(log, "second"):
        print("two")
    text = log.read_text()
    assert text.index("one") < text.index("second") < text.index("two")


def test_none_changes_nothing(capsys):
    with upstream_output(None) as fh:
        print("visible")
    assert fh is None and capsys.readouterr().out == "visible\n"


def test_an_open_stream_collects_the_block():
    import io

    buf = io.StringIO()
    with upstream_output(buf, "in memory"):
        print("kept in memory")
        warnings.warn("old code", SyntaxWarning)
    assert "in memory" in buf.getvalue() and "kept in memory" in buf.getvalue() and "SyntaxWarning" in buf.getvalue()
    assert not buf.closed
