"""``stomax bench``: samplers x model x seeds -> shards -> merged metrics table and figure.

The lead's ``stomax/cli.py`` registers :data:`bench_command` as ``stomax bench``; it also runs
as ``python -m stomax.bench``.
"""
from __future__ import annotations

import click

from ..errors import StomaxError
from .executors import RAY_TIMEOUT
from .grid import AUTO_SPACING
from .runner import (DEFAULT_BATCH_SIZE, DEFAULT_N_SAMPLES, DEFAULT_SAMPLERS, DEFAULT_STEPS,
                     MOLECULES_DRAWN, render_report, run_bench)

_EPILOG = """\b
Examples:
  stomax bench                                   # embedded model: default vs stomax vs ddim,
                                                 # native 1000 steps (the paper's setting)
  stomax bench --steps 50 --n-samples 100        # the few-step contrast
  stomax bench --samplers default,stomax,dpmpp_2m,dpmpp_2m_sde,sa_solver,heun \\
               --nfe 10,20,50,100,200 --out nfe     # quality vs network calls -> nfe/nfe.png
  stomax bench --samplers interp --param p_prime=0,0.25,0.5,0.75,1 \\
               --param p_double_prime=0,0.25,0.5,0.75 --out sweep   # Fig. 1 -> sweep/interp.png
  stomax bench --model edm:outputs/edm_qm9 --checkout ~/e3_diffusion_for_molecules \\
               --steps 50,100,1000 --n-samples 10000 --seeds 0-2 --executor ray
  stomax bench report --out sweep                # re-render tables / plots from the shards
"""


def _device(value: str) -> str:
    from ..device import DeviceError, resolve_device

    try:
        return str(resolve_device(value))
    except DeviceError as exc:
        raise click.ClickException(str(exc)) from None


def _fail(exc: Exception):
    from .._io import error_line

    raise click.ClickException(error_line(exc)) from exc


def given_command(ctx: click.Context) -> list[str]:
    """``stomax bench`` and the options given on the command line (or by environment), as
    words: the command that reruns (resumes) this run."""
    from click.core import ParameterSource

    words = ["stomax", "bench"]
    for param in ctx.command.params:
        if not isinstance(param, click.Option) or ctx.get_parameter_source(param.name) not in (
                ParameterSource.COMMANDLINE, ParameterSource.ENVIRONMENT):
            continue
        value = ctx.params[param.name]
        if param.is_flag:
            if param.secondary_opts and not value:
                words.append(param.secondary_opts[0])
            elif value:
                words.append(param.opts[0])
            continue
        for v in (value if param.multiple else (value,)):
            words += [param.opts[0], str(v)]
    return words


@click.group("bench", invoke_without_command=True, epilog=_EPILOG,
             context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.option("--model", "models", multiple=True, default=("embedded",), show_default=True,
              help="embedded, or edm:PATH / unigem:PATH / geobfn:PATH (PATH = the upstream "
                   "model/output directory); repeat it to bench several models in one table.")
@click.option("--checkout", "checkouts", multiple=True, metavar="DIR|NAME=DIR",
              help="Upstream repository root [default: $STOMAX_<NAME>_REPO]; NAME=DIR when the "
                   "models come from different codebases.")
@click.option("--samplers", default=DEFAULT_SAMPLERS, show_default=True,
              help="Comma list of sampler names, optionally with fixed parameters: "
                   "'default,stomax,interp(p_prime=0.5)'.")
@click.option("--param", "params", multiple=True, metavar="K=V1[,V2...]",
              help="Sweep a sampler parameter (a comma list is a grid; several --param make a "
                   "product; p_prime and p_double_prime are joined, not multiplied). Applies to "
                   "the samplers that take it.")
@click.option("--steps", default=None,
              help=f"Comma list of step counts ('native' = the model's own grid) [default: {DEFAULT_STEPS}].")
@click.option("--nfe", default=None, metavar="N[,M...]",
              help="Instead of --steps: network calls per chain; each sampler gets the step count "
                   "that spends them (heun: about N/2 steps).  Draws OUT/nfe.png.")
@click.option("--spacing", default=AUTO_SPACING, show_default=True, metavar="auto|uniform|logsnr|karras",
              help="Where a chain's time points lie (a comma list is a grid); auto: each sampler's "
                   "own (uniform for the family, logsnr for the few-step solvers); a sampler given "
                   "as 'NAME(spacing=karras)' keeps its own.")
@click.option("--n-samples", type=click.IntRange(min=1), default=DEFAULT_N_SAMPLES, show_default=True,
              help="Molecules per seed and row.")
@click.option("--seeds", default="0", show_default=True, help="Comma list or range A-B.")
@click.option("--batch-size", type=click.IntRange(min=1), default=DEFAULT_BATCH_SIZE, show_default=True,
              help="Molecules per network call (does not change the samples).")
@click.option("--shard-size", type=click.IntRange(min=1), default=None,
              help="Molecules per shard on disk (the unit of resume) [default: 100].")
@click.option("--out", type=click.Path(file_okay=False), default=None,
              help="Output directory; rerun with the same --out to resume "
                   "[default: ./stomax-bench/<model>-<config hash>].")
@click.option("--dataset", type=click.Choice(["qm9", "geom"]), default=None,
              help="Dataset of the evaluator [default: the model's].")
@click.option("--protocol", type=click.Choice(["edm", "revisited"]), default="edm", show_default=True,
              help="Evaluation protocol.")
@click.option("--novelty/--no-novelty", default=False, show_default=True,
              help="Also report novelty against the QM9 training SMILES.")
@click.option("--data-row/--no-data-row", default=True, show_default=True,
              help="Add the paper's 'Data' row: training molecules scored the same way (QM9).")
@click.option("--executor", type=click.Choice(["local", "ray"]), default="local", show_default=True,
              help="local: worker processes on this machine (--workers); ray: one Ray task per shard "
                   "(pip install 'stomax[ray]').")
@click.option("--workers", type=click.IntRange(min=0), default=0, show_default=True,
              help="Sampling processes of the local executor, one shard each at a time (0 = one per "
                   "core available, 1 on a GPU). The samples do not depend on it.")
@click.option("--device", default="auto", show_default=True, help="cpu, cuda, cuda:1 or auto.")
@click.option("--threads", type=click.IntRange(min=0), default=1, show_default=True,
              help="torch CPU threads per sampling process (0 = torch's default). 1 is fastest on a "
                   "busy machine and keeps local and Ray runs bit-identical.")
@click.option("--ray-address", default=None, help="Ray cluster to join (HOST:PORT of its head, or auto) "
                                                   "[default: $RAY_ADDRESS, else the cluster running on "
                                                   "this machine, else a local Ray].")
@click.option("--ray-num-cpus", type=click.IntRange(min=1), default=None,
              help="Start a private local Ray with this many CPUs for this run (even where a "
                   "cluster already runs on this machine); ignored, with a line saying so, "
                   "with --ray-address.")
@click.option("--ray-timeout", type=click.FloatRange(min=0.1), default=RAY_TIMEOUT, show_default=True,
              metavar="SECONDS",
              help="Give up (one line: what is safe on disk and the command that resumes) when "
                   "the Ray cluster's head stops answering for this long.")
@click.option("--plugin", "plugins", multiple=True, metavar="MODULE|FILE.py",
              help="Load an extra stomax plugin (adapter or sampler) that is not installed.")
@click.option("--molecules/--no-molecules", "write_mols", default=True, show_default=True,
              help="Write each row's molecules to OUT/molecules/<row>.sdf (the evaluator's bonds, "
                   "per-molecule stomax_stable / stomax_valid / stomax_reason) and a PNG grid.")
@click.option("--png-molecules", type=click.IntRange(min=0), default=MOLECULES_DRAWN, show_default=True,
              help="Molecules drawn per row in OUT/molecules/<row>.png (0: no PNG).")
@click.option("--classifier", type=click.Path(file_okay=False, exists=True), default=None,
              help="A property classifier (EDM's qm9/property_prediction: args.pickle + "
                   "best_checkpoint.npy) for a conditional model: adds MAE(<property>) per row and the "
                   "classifier's MAE on real molecules to the Data row.")
@click.option("--report-only", is_flag=True, help="Only re-render the reports from the shards in --out.")
@click.option("--progress/--no-progress", default=True, show_default=True, help="Progress bars.")
@click.pass_context
def bench_command(ctx, models, checkouts, samplers, params, steps, nfe, spacing, n_samples, seeds, batch_size,
                  shard_size, out, dataset, protocol, novelty, data_row, executor, workers, device, threads,
                  ray_address, ray_num_cpus, ray_timeout, plugins, write_mols, png_molecules, classifier,
                  report_only, progress):
    """Benchmark samplers on a trained model: the paper's table (and Fig. 1 for
    interpolation sweeps), from resumable shards.

    Every (sampler, parameters, steps, seed, chunk of molecules) is one shard on disk
    (samples + manifest); a killed run resumes where it stopped when rerun with the same
    --out, and a changed configuration in that --out is refused.
    """
    if ctx.invoked_subcommand is not None:
        return
    try:
        if report_only:
            if out is None:
                raise click.UsageError("--report-only needs --out DIR")
            render_report(out, protocol=protocol, novelty=novelty, data_row=data_row, plugins=plugins,
                          molecules=png_molecules if write_mols else None, classifier=classifier,
                          progress=progress, echo=click.echo)
            return
        run_bench(model=list(models), checkout=list(checkouts), samplers=samplers, params=params, steps=steps,
                  nfe=nfe, spacing=spacing, n_samples=n_samples, seeds=seeds, batch_size=batch_size,
                  shard_size=shard_size,
                  out=out, dataset=dataset, protocol=protocol, executor=executor,
                  device=_device(device), threads=threads, workers=workers, plugins=plugins,
                  ray_address=ray_address, ray_num_cpus=ray_num_cpus, ray_timeout=ray_timeout, novelty=novelty,
                  data_row=data_row, molecules=png_molecules if write_mols else None, classifier=classifier,
                  progress=progress, echo=click.echo, command=given_command(ctx))
    except BrokenPipeError:
        raise
    except (StomaxError, OSError) as exc:
        _fail(exc)


@bench_command.command("report")
@click.option("--out", type=click.Path(file_okay=False, exists=True), required=True,
              help="A bench output directory.")
@click.option("--protocol", type=click.Choice(["edm", "revisited"]), default="edm", show_default=True)
@click.option("--novelty/--no-novelty", default=False, show_default=True)
@click.option("--data-row/--no-data-row", default=True, show_default=True)
@click.option("--plugin", "plugins", multiple=True, metavar="MODULE|FILE.py")
@click.option("--molecules/--no-molecules", "write_mols", default=True, show_default=True)
@click.option("--png-molecules", type=click.IntRange(min=0), default=MOLECULES_DRAWN, show_default=True)
@click.option("--classifier", type=click.Path(file_okay=False, exists=True), default=None,
              help="A property classifier (EDM's qm9/property_prediction: args.pickle + "
                   "best_checkpoint.npy) for a conditional model: adds MAE(<property>) per row and the "
                   "classifier's MAE on real molecules to the Data row.")
@click.option("--progress/--no-progress", default=True, show_default=True)
def report_command(out, protocol, novelty, data_row, plugins, write_mols, png_molecules, classifier, progress):
    """Re-render results.{md,csv,json} and the figure from the shards in --out (no sampling;
    an unfinished run is reported with its incomplete rows marked)."""
    try:
        render_report(out, protocol=protocol, novelty=novelty, data_row=data_row, plugins=plugins,
                      molecules=png_molecules if write_mols else None, classifier=classifier,
                      progress=progress, echo=click.echo)
    except BrokenPipeError:
        raise
    except (StomaxError, OSError) as exc:
        _fail(exc)


main = bench_command
