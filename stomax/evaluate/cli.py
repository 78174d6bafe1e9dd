"""``stomax eval FILE``: the shared evaluator on the command line."""
from __future__ import annotations

import json
import sys

import click


@click.command("eval")
@click.argument("files", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("--dataset", type=click.Choice(["qm9", "geom"]), default="qm9", show_default=True,
              help="Atom decoder and bond rules (GEOM-Drugs: EDM's 16 elements, single bonds for RDKit).")
@click.option("--protocol", type=click.Choice(["edm", "revisited"]), default="edm", show_default=True,
              help="'edm' (every paper in the table) or the opt-in charge/aromatic-aware, single-fragment "
                   "'revisited' protocol (Nikitin et al. 2025).")
@click.option("--reference", default=None,
              help="Novelty reference: 'qm9' (QM9 training SMILES), or a file of SMILES (.txt one per line, "
                   ".json list, .pickle list such as EDM's qm9_smiles.pickle).")
@click.option("--json", "as_json", is_flag=True, help="Print the metrics as JSON.")
@click.option("--molecules", "per_molecule", type=click.Path(dir_okay=False), default=None,
              help="Also write per-molecule records (JSON lines) to this file.")
@click.option("--sdf", "sdf_out", type=click.Path(dir_okay=False), default=None,
              help="Write the molecules to this SDF with the evaluator's bonds and per-molecule "
                   "stomax_stable / stomax_valid / stomax_reason / stomax_unstable_atoms properties.")
@click.option("--png", "png_out", type=click.Path(dir_okay=False), default=None,
              help="Draw the first --png-molecules molecules as a grid of 2D depictions (legends "
                   "stable/unstable, valid/invalid; unstable atoms highlighted) to this PNG.")
@click.option("--png-molecules", type=click.IntRange(min=1), default=24, show_default=True,
              help="How many molecules the PNG shows.")
@click.option("--n-jobs", type=int, default=None, help="RDKit worker processes (default: CPUs available).")
def eval_command(files, dataset, protocol, reference, as_json, per_molecule, sdf_out, png_out, png_molecules,
                 n_jobs):
    """Score molecule files (.npz molecule arrays, .xyz, .sdf).  Several files
    (e.g. shards) are merged first, so uniqueness is over the merged set."""
    from stomax.evaluate import evaluate_file, merge_reports
    from stomax.evaluate.io import MoleculeFileError

    reports, arrays = [], []
    for f in files:
        try:
            rep, d = evaluate_file(f, dataset=dataset, protocol=protocol, n_jobs=n_jobs, return_arrays=True)
        except (MoleculeFileError, FileNotFoundError, ValueError) as e:
            raise click.ClickException(str(e)) from None
        reports.append(rep)
        if sdf_out or png_out:
            arrays.append(_normalised(d, dataset, protocol))
    try:
        rep = merge_reports(reports, reference_smiles=reference) if (len(reports) > 1 or reference) else reports[0]
    except (FileNotFoundError, ValueError) as e:
        raise click.ClickException(str(e)) from None
    if per_molecule:
        with open(per_molecule, "w") as fh:
            for r in rep.molecules:
                fh.write(json.dumps(r.to_dict()) + "\n")
    if sdf_out or png_out:
        _export(rep, arrays, sdf_out, png_out, png_molecules)
    if as_json:
        click.echo(json.dumps(rep.metrics, indent=2))
    else:
        if len(files) > 1:
            click.echo(f"merged {len(files)} files")
        click.echo(rep.table())


def _normalised(d: dict, dataset: str, protocol: str) -> dict:
    """A file's arrays as (positions, type indices, mask[, formal charges]) for concatenation."""
    from stomax.evaluate import tables
    from stomax.evaluate.core import _norm_dataset, coerce_inputs

    P, T, mask = coerce_inputs(d["positions"], d["atom_types"], d.get("node_mask"),
                               tables.DECODERS[_norm_dataset(dataset)])
    out = {"positions": P, "atom_types": T, "node_mask": mask}
    if protocol == "revisited" and d.get("formal_charges") is not None:
        out["formal_charges"] = d["formal_charges"]
    return out


def _export(rep, arrays, sdf_out, png_out, png_molecules) -> None:
    from stomax.evaluate.export import write_png, write_sdf
    from stomax.evaluate.io import concat_arrays

    a = concat_arrays(arrays)
    args = (rep, a["positions"], a["atom_types"], a["node_mask"], a.get("formal_charges"))
    try:
        if sdf_out:
            n = write_sdf(sdf_out, *args)
            click.echo(f"wrote {n} molecules with the evaluator's bonds to {sdf_out}", err=True)
        if png_out:
            n = write_png(png_out, *args, n=png_molecules)
            click.echo(f"drew the first {n} molecules to {png_out}", err=True)
    except OSError as e:
        raise click.ClickException(f"cannot write the molecules: {e}") from None
