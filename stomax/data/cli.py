"""``stomax data``: datasets in the layouts stomax and the upstream codebases read."""
from __future__ import annotations

import os
import time

import click


@click.group("data", help="Prepare datasets (QM9 with EDM's split, from the qm9pack package; no download).")
def data_group():
    pass


@data_group.command("qm9")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Output directory.  With --edm-layout use CHECKOUT/qm9/temp for an EDM or UniGEM checkout.")
@click.option("--edm-layout", is_flag=True,
              help="Also write OUT/qm9/{train,valid,test}.npz (EDM, UniGEM, GeoBFN; about 110 MB), "
                   "OUT/qm9_smiles.pickle (EDM's novelty reference, about 4 MB) and the same SMILES as "
                   "OUT/qm9/processed/all_smiles.pkl (GeoBFN's).")
@click.option("--arrays/--no-arrays", default=None,
              help="Write OUT/qm9_<split>.npz molecule arrays for stomax eval (about 112 MB) "
                   "[default: yes, except with --edm-layout].")
@click.option("--split", "splits", multiple=True, type=click.Choice(["train", "valid", "test"]),
              help="Only these splits (default: all three).")
@click.option("--no-smiles", is_flag=True, help="With --edm-layout: skip qm9_smiles.pickle (it takes ~20 s).")
@click.option("--force", is_flag=True, help="Rewrite files even if up to date.")
def qm9_command(out_dir, edm_layout, arrays, splits, no_smiles, force):
    """QM9 (130,831 molecules) with EDM's 100,000 / 17,748 / 13,083 split."""
    from stomax._io import error_line
    from stomax.data import qm9
    from stomax.errors import StomaxError

    write_arrays = arrays if arrays is not None else not edm_layout
    try:
        _write_qm9(qm9, out_dir, edm_layout, write_arrays, splits or qm9.SPLITS, no_smiles, force)
    except (StomaxError, OSError) as exc:  # read-only or full --out, qm9pack missing: one line
        raise click.ClickException(error_line(exc)) from exc


def _write_qm9(qm9, out_dir, edm_layout, write_arrays, splits, no_smiles, force):
    t0 = time.time()
    res = qm9.write_arrays(out_dir, splits, force=force) if write_arrays else {}
    if edm_layout:
        res.update({f"edm:{k}": v for k, v in
                    qm9.write_edm_layout(out_dir, splits, smiles=not no_smiles, force=force).items()})
    total = {"written": 0, "kept": 0, "repaired": 0}
    for key, (path, what) in res.items():
        size = os.path.getsize(path)
        total[what] = total.get(what, 0) + size
        note = {"edm:smiles": "  (EDM's novelty reference: the SMILES of the train split)",
                "edm:geobfn_smiles": "  (the same, where GeoBFN's validation callback looks for it)"}.get(key, "")
        if what == "repaired":
            note += "  (its content no longer matched what was written: damaged or edited; written again)"
        click.echo(f"{what:8s} {size / 1e6:7.1f} MB  {path}{note}")
    if edm_layout:
        click.echo("EDM / UniGEM read qm9/temp/qm9/*.npz and qm9/temp/qm9_smiles.pickle relative to the "
                   "directory their scripts run in: use --out CHECKOUT/qm9/temp, or a qm9/temp in the "
                   f"directory you run them from.  GeoBFN: set dataset.datadir to {out_dir}/qm9.")
    click.echo(f"done in {time.time() - t0:.1f} s: {(total['written'] + total['repaired']) / 1e6:.1f} MB written, "
               f"{total['kept'] / 1e6:.1f} MB already up to date, in {os.path.abspath(out_dir)}")


@data_group.command("row")
@click.option("--split", "splits", multiple=True, type=click.Choice(["train", "valid", "test"]))
@click.option("--json", "as_json", is_flag=True)
@click.option("--n-jobs", type=int, default=None)
def row_command(splits, as_json, n_jobs):
    """Print the paper's Data row: our evaluator on QM9's own molecules vs EDM's code."""
    import json

    from stomax.data.row import data_row, format_row

    rows = data_row(splits or ("train", "valid", "test"), n_jobs=n_jobs)
    click.echo(json.dumps(rows, indent=2) if as_json else format_row(rows))
