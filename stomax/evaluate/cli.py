"""``stomax eval FILE``: the shared evaluator on the command line."""
from __future__ import annotations

import json
import os
import warnings

import click


def _reference(reference, load_reference):
    """--reference: 'qm9' is the QM9 training SMILES (fetched here, by the caller: the evaluator
    does not reach into the data), anything else a SMILES file."""
    if not reference:
        return None
    if str(reference).lower() in ("qm9", "qm9-train", "qm9_train"):
        from stomax.data.qm9 import train_smiles

        return set(train_smiles())
    return load_reference(reference)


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
    (e.g. shards) are merged first, so uniqueness is over the merged set.

    Everything is checked before anything is scored: each file must be readable and well formed
    (a malformed file is refused, naming the line or array), a file named twice is refused,
    --reference must load and --molecules must be writable."""
    from stomax._io import atomic_path, require_writable_folder
    from stomax.errors import StomaxError
    from stomax.evaluate import merge_reports
    from stomax.evaluate.core import load_reference
    from stomax.evaluate.io import evaluate_file, read_molecules

    try:
        _refuse_duplicates(files)
        for path, opt in ((per_molecule, "--molecules"), (sdf_out, "--sdf"), (png_out, "--png")):
            if path:
                require_writable_folder(path, opt)
        ref = _reference(reference, load_reference)
        parsed = [(f, read_molecules(f, dataset=dataset)) for f in files]
        for w in _same_content_warnings(files):
            click.echo(f"warning: {w}", err=True)
        reports = []
        for f, d in parsed:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # the report carries them; printed once below
                r = evaluate_file(f, dataset=dataset, protocol=protocol, n_jobs=n_jobs, molecules=d)
            r.warnings = [f"{f}: {w}" for w in r.warnings]
            reports.append(r)
        rep = merge_reports(reports, reference_smiles=ref) if (len(reports) > 1 or ref is not None) else reports[0]
        if per_molecule:
            with atomic_path(per_molecule) as tmp, open(tmp, "w") as fh:
                for r in rep.molecules:
                    fh.write(json.dumps(r.to_dict()) + "\n")
        if sdf_out or png_out:
            _export(rep, [_normalised(d, dataset, protocol) for _, d in parsed], sdf_out, png_out, png_molecules)
    except (StomaxError, FileNotFoundError, ValueError) as e:
        raise click.ClickException(str(e)) from None
    for w in rep.warnings:
        click.echo(f"warning: {w}", err=True)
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
    """``--sdf`` / ``--png``: the merged molecules with the evaluator's bonds and verdicts."""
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


def _refuse_duplicates(files) -> None:
    """The same file twice would count its molecules twice (uniqueness halves): refuse it."""
    seen = {}
    for f in files:
        key = os.path.abspath(f)
        try:
            st = os.stat(f)
            key = (st.st_dev, st.st_ino)  # also catches a link or another spelling of the path
        except OSError:
            pass  # reported as missing / unreadable when it is read
        if key in seen:
            raise click.ClickException(f"{f}: given twice (also as {seen[key]}); each file is scored once, "
                                       "so name it once")
        seen[key] = f


def _same_content_warnings(files) -> list[str]:
    """Different files with identical bytes (a copied shard) are scored, with a warning."""
    from stomax._io import sha256_file

    by_hash = {}
    for f in files:
        by_hash.setdefault(sha256_file(f), []).append(f)
    return [f"{', '.join(group)} have identical contents: their molecules are counted "
            f"{len(group)} times (uniqueness over the merged set drops)"
            for group in by_hash.values() if len(group) > 1]
