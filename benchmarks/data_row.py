"""Print the paper's "Data" row: the shared evaluator (EDM protocol) on QM9's
own molecules, per split, next to what EDM's released code gives.

    python benchmarks/data_row.py [--split train --split test] [--json]
    (same as: stomax data row)
"""
from __future__ import annotations

import json
import pathlib
import sys

import click

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
from stomax.data.row import EDM_CODE, KEYS, PAPER, data_row, format_row, r2  # noqa: E402,F401


@click.command()
@click.option("--split", "splits", multiple=True, type=click.Choice(["train", "valid", "test"]))
@click.option("--json", "as_json", is_flag=True)
@click.option("--n-jobs", type=int, default=None)
def main(splits, as_json, n_jobs):
    rows = data_row(splits or ("train", "valid", "test"), n_jobs=n_jobs)
    click.echo(json.dumps(rows, indent=2) if as_json else format_row(rows))


if __name__ == "__main__":
    sys.exit(main())
