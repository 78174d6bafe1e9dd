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
@click.option("--n-jobs", type=int, default=None, help="RDKit worker processes (default: CPUs available).")
def eval_command(files, dataset, protocol, reference, as_json, per_molecule, n_jobs):
    """Score molecule files (.npz molecule arrays, .xyz, .sdf).  Several files
    (e.g. shards) are merged first, so uniqueness is over the merged set."""
    from stomax.evaluate import evaluate_file, merge_reports
    from stomax.evaluate.io import MoleculeFileError

    reports = []
    for f in files:
        try:
            reports.append(evaluate_file(f, dataset=dataset, protocol=protocol, n_jobs=n_jobs))
        except (MoleculeFileError, FileNotFoundError, ValueError) as e:
            raise click.ClickException(str(e)) from None
    try:
        rep = merge_reports(reports, reference_smiles=reference) if (len(reports) > 1 or reference) else reports[0]
    except (FileNotFoundError, ValueError) as e:
        raise click.ClickException(str(e)) from None
    if per_molecule:
        with open(per_molecule, "w") as fh:
            for r in rep.molecules:
                fh.write(json.dumps(r.to_dict()) + "\n")
    if as_json:
        click.echo(json.dumps(rep.metrics, indent=2))
    else:
        if len(files) > 1:
            click.echo(f"merged {len(files)} files")
        click.echo(rep.table())
