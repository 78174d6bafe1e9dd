"""The ``stomax`` command line.  Heavy subcommands are imported only when used."""
from __future__ import annotations

import importlib
import json
import sys

import click

from . import __version__
from .errors import StomaxError

#: subcommands living in other modules: name -> "module:attribute"
LAZY_COMMANDS = {
    "eval": "stomax.evaluate.cli:eval_command",
    "data": "stomax.data.cli:data_group",
    "bench": "stomax.bench.cli:bench_command",
    "demo-model": "stomax.demo:demo_command",
}

class AdapterName(click.ParamType):
    """``--repo NAME``: any registered adapter with an upstream checkout to patch (the choices
    come from the registry, so a third-party adapter package is offered like the built-ins)."""

    name = "adapter"

    def choices(self) -> list[str]:
        from .plugins import adapters

        return sorted(n for n, a in adapters().items() if a.module_file)

    def get_metavar(self, param, ctx=None):  # click >= 8.2 passes ctx
        return "[" + "|".join(self.choices()) + "]"

    def convert(self, value, param, ctx):
        names = self.choices()
        if value not in names:
            self.fail(f"{value!r} is not a registered adapter with a checkout; choose from {', '.join(names)} "
                      "(`stomax adapters` lists them)", param, ctx)
        return value

    def shell_complete(self, ctx, param, incomplete):
        from click.shell_completion import CompletionItem

        return [CompletionItem(n) for n in self.choices() if n.startswith(incomplete)]


REPO = AdapterName()


class LazyGroup(click.Group):
    """A group whose listed subcommands are imported on first use (fast ``--help``)."""

    def list_commands(self, ctx):
        return sorted(set(super().list_commands(ctx)) | set(LAZY_COMMANDS))

    def get_command(self, ctx, name):
        if name in LAZY_COMMANDS:
            module, attr = LAZY_COMMANDS[name].split(":")
            try:
                return getattr(importlib.import_module(module), attr)
            except (ImportError, AttributeError) as exc:
                why = str(exc)

                @click.command(name, help=f"(unavailable: {why})")
                def broken():
                    raise click.ClickException(f"`stomax {name}` cannot load: {why}")
                return broken
        return super().get_command(ctx, name)

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except BrokenPipeError:  # `stomax ... | head`: not an error of ours
            raise
        except (StomaxError, OSError) as exc:  # an environment fault: one line, no traceback
            from ._io import error_line

            raise click.ClickException(error_line(exc)) from exc


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="stomax")
def cli():
    """Swap the sampler of trained 3D molecule generators for the DDPM / DDIM / StoMax family."""


@cli.command("samplers")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def samplers_command(as_json):
    """List the samplers the loaded plugins provide, with their parameters."""
    from .plugins import sampler_specs

    specs = sampler_specs()
    if as_json:
        click.echo(json.dumps({n: {"summary": s.summary, "params": dict(s.params)}
                               for n, s in sorted(specs.items())}, indent=2))
        return
    for name, spec in sorted(specs.items()):
        click.echo(f"{name:10s} {spec.summary}")
        for p, desc in spec.params.items():
            click.echo(f"{'':12s}{p}: {desc}")


@cli.command("adapters")
def adapters_command():
    """List the loaded adapters (one per upstream codebase) and plugins that failed to load."""
    from .plugins import adapters, load_errors

    for name, adapter in sorted(adapters().items()):
        click.echo(f"{name:10s} {adapter.summary}")
        for opt, desc in (adapter.options or {}).items():
            click.echo(f"{'':12s}option {opt}: {desc}")
    for name, err in sorted(load_errors.items()):
        click.echo(f"{name:10s} (failed to load: {err})", err=True)


def _params(values):
    from .params import parse_params

    return parse_params(values)


@cli.command("patch")
@click.option("--repo", type=REPO, required=True, help="Which upstream codebase (a registered adapter).")
@click.option("--path", "path", type=click.Path(file_okay=False), required=True, help="Checkout root.")
@click.option("--sampler", default="stomax", show_default=True, help="Sampler name (see `stomax samplers`).")
@click.option("--param", "params", multiple=True, metavar="K=V", help="Sampler parameter or adapter option.")
def patch_command(repo, path, sampler, params):
    """Make the checkout's own scripts sample with SAMPLER (undo with `stomax unpatch`)."""
    from . import checkout

    state = checkout.patch(repo, path, sampler, _params(params))
    click.echo(f"patched {state.root / state.module_file}: {state.config['repo']} now samples with "
               f"{state.config['label']}" + (f" options={state.config['options']}" if state.config["options"] else ""))
    click.echo(f"undo with: stomax unpatch --path {state.root}")


@cli.command("unpatch")
@click.option("--path", "path", type=click.Path(file_okay=False), required=True, help="Checkout root.")
@click.option("--force", is_flag=True, help="Restore even if the patched file was edited since.")
def unpatch_command(path, force):
    """Restore a patched checkout byte for byte."""
    from . import checkout

    state = checkout.unpatch(path, force=force)
    click.echo(f"restored {state.root / state.module_file} (sha256 {state.original_sha256[:12]}…)")


@cli.command("status")
@click.option("--path", "path", type=click.Path(file_okay=False, exists=True), default=".", show_default=True)
@click.option("--json", "as_json", is_flag=True)
def status_command(path, as_json):
    """Say whether a checkout is patched, and with what."""
    from . import checkout

    st = checkout.status(path)
    if as_json:
        click.echo(json.dumps(st, indent=2))
    elif not st["patched"]:
        click.echo(f"{st['path']}: not patched (native sampler)")
    else:
        click.echo(f"{st['path']}: {st['repo']} samples with {st['sampler']}"
                   + (f" options={st['options']}" if st["options"] else "")
                   + ("" if st["intact"] else f"  [WARNING: {st['module_file']} was edited since patching]"))


@cli.command("run", context_settings={"ignore_unknown_options": True, "allow_interspersed_args": False})
@click.option("--repo", type=REPO, required=True, help="Which upstream codebase (a registered adapter).")
@click.option("--sampler", default="stomax", show_default=True)
@click.option("--param", "params", multiple=True, metavar="K=V")
@click.argument("command", nargs=-1, type=click.UNPROCESSED, required=True)
def run_command(repo, sampler, params, command):
    """Run one upstream COMMAND with the sampler patched in memory (nothing on disk changes).

    Example: stomax run --repo edm --sampler stomax -- python eval_analyze.py --model_path M
    """
    from . import checkout

    sys.exit(checkout.run(repo, sampler, _params(params), command))


def main(argv=None):
    cli.main(args=argv, prog_name="stomax")


if __name__ == "__main__":  # pragma: no cover
    main()
