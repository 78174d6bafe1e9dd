"""Print the paper's "Data" row: the shared evaluator (EDM protocol) on QM9's
own molecules, per split, next to what EDM's released code gives.

    python benchmarks/data_row.py [--split train --split test] [--json]

The same command as ``stomax data row`` (``stomax.data.cli.row_command``).
"""
from __future__ import annotations

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
from stomax.data.cli import row_command  # noqa: E402

if __name__ == "__main__":
    row_command()
