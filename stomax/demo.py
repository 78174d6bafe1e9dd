"""A small demo model in the upstream's own output layout, built from the user's checkout
(``stomax demo-model``; GeoBFN: :func:`write_geobfn_demo`).

Nobody outside the authors has EDM / UniGEM weights at hand, yet ``stomax patch`` is best tried
on the upstream's own scripts.  :func:`write_demo_model` builds the upstream model with the
checkout's own code (``qm9.models.get_model``), small (``nf`` x ``n_layers``), with random weights
or briefly trained on QM9 (EDM only, with the checkout's own loss), and writes what
``eval_analyze.py`` loads:

    OUT/args.pickle                 the argparse.Namespace main_qm9.py would have written
    OUT/generative_model_ema.npy    torch.save state dict (what eval_analyze.py loads)
    OUT/generative_model.npy        the same weights

Nothing of the upstream is copied: the model is built at run time from the checkout given.
A random-weight model samples garbage molecules, which is all a walk-through of the patch needs.
"""
from __future__ import annotations

import argparse
import os
import pickle
from pathlib import Path

from .errors import StomaxError

REPOS = ("edm", "unigem", "geobfn")


class DemoError(StomaxError, ValueError):
    """A demo model cannot be built from what was given."""


def tiny_args(flavour: str = "edm", dataset: str = "qm9", *, nf: int = 32, n_layers: int = 2,
              timesteps: int = 1000, **overrides) -> argparse.Namespace:
    """An ``argparse.Namespace`` like the ``args.pickle`` EDM's / UniGEM's ``main_qm9.py`` writes
    (their published settings: polynomial_2 schedule, precision 1e-5, l2 loss, norm [1, 4, 10],
    EMA), shrunk to ``nf`` x ``n_layers``.  ``dataset="geom"`` gives the GEOM-Drugs settings
    (no charges).  UniGEM: the README's DGAP model with the atom-type and property heads."""
    a = dict(
        exp_name="stomax_tiny", model="egnn_dynamics", probabilistic_model="diffusion",
        diffusion_steps=timesteps, diffusion_noise_schedule="polynomial_2", diffusion_noise_precision=1e-5,
        diffusion_loss_type="l2", n_epochs=1, batch_size=4, lr=1e-4, brute_force=False, actnorm=True,
        break_train_epoch=False, dp=False, condition_time=True, clip_grad=True, trace="hutch",
        n_layers=n_layers, inv_sublayers=1, nf=nf, tanh=True, attention=True, norm_constant=1,
        sin_embedding=False, ode_regularization=0.001, dataset=dataset, datadir="qm9/temp",
        filter_n_atoms=None, dequantization="argmax_variational", n_report_steps=1, wandb_usr=None,
        no_wandb=True, online=False, no_cuda=True, save_model=True, generate_epochs=1, num_workers=0,
        test_epochs=1, data_augmentation=False, conditioning=[], resume=None, start_epoch=0,
        ema_decay=0.9999, augment_noise=0, n_stability_samples=4, normalize_factors=[1, 4, 10],
        remove_h=False, include_charges=(dataset == "qm9"), visualize_every_batch=1e8,
        normalization_factor=1, aggregation_method="sum", cuda=False, context_node_nf=0, current_epoch=0,
    )
    if dataset == "geom":
        a.update(filter_molecule_size=None, sequential=False)
    if flavour == "unigem":
        a.update(model="DGAP", property_pred=1, atom_type_pred=1, branch_layers_num=1,
                 target_property="lumo", sep_noisy_node=1, use_prop_pred=1, prediction_threshold_t=10,
                 freeze_gradient=False, bfn_schedule=0, bfn_str=0, optimal_sampling=0, finetune=False)
    a.update(overrides)
    return argparse.Namespace(**a)


def build_model(checkout, args, *, seed: int = 0, flavour: str = "edm"):
    """Build ``args``'s model with the checkout's own ``qm9.models.get_model`` (random weights
    from ``torch.manual_seed(seed)``); returns ``(model, nodes_dist, dataset_info)``.  What the
    upstream prints while it is imported and built (its whole noise schedule) is dropped.
    ``flavour`` is kept for callers; UniGEM's missing compiled dependencies get the scoped
    import-only stand-ins of :func:`stomax.compat.stand_ins` either way."""
    import torch

    from ._log import upstream_output
    from .compat import import_checkout, stand_ins

    with upstream_output(os.devnull, "build"):
        with stand_ins():
            models, datasets_config = import_checkout(checkout, ["qm9.models", "configs.datasets_config"])
        info = datasets_config.get_dataset_info(args.dataset, args.remove_h)
        train = None
        if getattr(args, "conditioning", None):  # its property distribution needs the training split
            from .conditional import dataloaders

            train = dataloaders(checkout, args)["train"]
        torch.manual_seed(seed)
        model, nodes_dist, _ = models.get_model(args, torch.device("cpu"), info, train)
    model.eval()
    return model, nodes_dist, info


def save_model_dir(model, args, out, ema_model=None) -> Path:
    """Write ``out/args.pickle`` + ``generative_model_ema.npy`` + ``generative_model.npy`` (torch.save
    state dicts, the names ``eval_analyze.py`` loads)."""
    import torch

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "args.pickle", "wb") as fh:
        pickle.dump(args, fh)
    torch.save((ema_model or model).state_dict(), out / "generative_model_ema.npy")
    torch.save(model.state_dict(), out / "generative_model.npy")
    return out


def _qm9_batches(batch_size: int, seed: int, include_charges: bool, context=None):
    """Endless random batches of QM9 training molecules in EDM's training format;
    ``context=(properties, norms)``: also EDM's context (``qm9.utils.prepare_context``: the
    normalised properties on every atom) for a conditional model, else None."""
    import numpy as np
    import torch

    from .data.qm9 import load_split

    d = load_split("train", properties=context is not None)
    rng = np.random.default_rng(seed)
    z = np.array([1, 6, 7, 8, 9])
    while True:
        idx = rng.choice(len(d["positions"]), size=batch_size, replace=False)
        mask = torch.from_numpy(d["node_mask"][idx])
        n = int(mask.sum(1).max())
        mask = mask[:, :n]
        x = torch.from_numpy(d["positions"][idx, :n]).float()
        types = torch.from_numpy(d["atom_types"][idx, :n])
        node_mask = mask.float().unsqueeze(2)
        x = (x - (x * node_mask).sum(1, keepdim=True) / node_mask.sum(1, keepdim=True)) * node_mask
        one_hot = torch.nn.functional.one_hot(types, 5).float() * node_mask
        charges = torch.from_numpy(z)[types].float().unsqueeze(2) * node_mask if include_charges \
            else torch.zeros(0)
        edge = (node_mask * node_mask.transpose(1, 2)) * (1 - torch.eye(n)).unsqueeze(0)
        ctx = None
        if context is not None:
            props, norms = context
            ctx = torch.cat([((torch.from_numpy(d[p][idx]).float() - norms[p]["mean"]) / norms[p]["mad"])
                             .view(-1, 1, 1).expand(-1, n, 1) for p in props], 2) * node_mask
        yield x, {"categorical": one_hot, "integer": charges}, node_mask, edge.reshape(batch_size * n * n, 1), ctx


def train(checkout, model, nodes_dist, args, steps: int, *, batch_size: int = 32, lr: float = 1e-3,
          seed: int = 0, progress: bool = True):
    """A short training run with the checkout's own loss (``qm9.losses.compute_loss_and_nll``);
    returns the list of losses.  EDM only."""
    import torch
    from tqdm.auto import tqdm

    from .compat import import_checkout

    (losses,) = import_checkout(checkout, ["qm9.losses"])
    opt = torch.optim.Adam(model.parameters(), lr=lr, amsgrad=True)
    context = None
    if getattr(args, "conditioning", None):
        from . import conditional

        norms = conditional.property_norms(checkout, conditional.dataloaders(checkout, args), args.conditioning,
                                           args.dataset)
        context = (list(args.conditioning), norms)
    batches = _qm9_batches(batch_size, seed, bool(args.include_charges), context)
    torch.manual_seed(seed)
    model.train()
    out = []
    for _ in tqdm(range(int(steps)), desc="training the demo model", unit="step", disable=not progress,
                  dynamic_ncols=True):
        x, h, node_mask, edge_mask, ctx = next(batches)
        nll, _, _ = losses.compute_loss_and_nll(args, model, nodes_dist, x, h, node_mask, edge_mask, ctx)
        opt.zero_grad()
        nll.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        out.append(float(nll.detach()))
    model.eval()
    return out


#: the properties EDM's conditional experiments use (its Table 3)
CONDITIONING_PROPERTIES = ("alpha", "gap", "homo", "lumo", "mu", "Cv")
#: training steps of the EDM demo by default: random EDM weights are chaotic (|eps_hat| ~ 1e4),
#: StoMax's larger early variance then overflows within 1000 steps; 25 steps already tame it
DEMO_TRAIN_STEPS = 100
#: eval_analyze.py's NLL pass reads only the molecules with this many atoms (27 validation, 21
#: test molecules) instead of all 30,831 (seven minutes on a CPU); 0 = all
DEMO_FILTER_N_ATOMS = 9


def write_demo_model(repo: str, checkout, out, *, train_steps: int | None = None, nf: int = 32,
                     n_layers: int = 2, seed: int = 0, datadir: str = "qm9/temp", batch_size: int = 128,
                     filter_n_atoms: int = DEMO_FILTER_N_ATOMS, conditioning: str | None = None,
                     progress: bool = True) -> dict:
    """Write a demo model for ``repo`` (edm or unigem) built from ``checkout`` into ``out``.

    ``train_steps``: None = :data:`DEMO_TRAIN_STEPS` for EDM, 0 (random weights) for UniGEM.
    ``datadir`` goes into ``args.pickle`` (where ``eval_analyze.py`` looks for
    ``qm9/{train,valid,test}.npz``, relative to the directory it runs in); ``batch_size`` and
    ``filter_n_atoms`` (EDM's own option; 0 = None) shape its NLL pass over the validation and
    test splits (sampling does not depend on them).  ``conditioning`` (EDM): a model conditioned
    on that QM9 property, as EDM's ``main_qm9.py --conditioning alpha --dataset qm9_second_half``
    writes it (what its ``eval_conditional_qm9.py`` loads; no filter_n_atoms: its property
    distribution needs every atom count).  Returns what was written."""
    repo = str(repo).lower()
    if repo not in REPOS:
        raise DemoError(f"--repo {repo!r}: demo models exist for {', '.join(REPOS)}")
    if repo == "geobfn":
        if train_steps:
            raise DemoError("--train-steps: brief training is implemented for EDM; a geobfn demo model "
                            "has random weights (drop --train-steps)")
        return write_geobfn_demo(checkout, out, hidden_nf=nf, n_layers=n_layers, seed=seed)
    root = Path(checkout).expanduser()
    marker = root / "equivariant_diffusion" / "en_diffusion.py"
    if not marker.is_file():
        raise DemoError(f"--checkout {checkout}: not an {repo.upper()} checkout (no "
                        f"equivariant_diffusion/en_diffusion.py); pass the repository root")
    if train_steps is None:
        train_steps = DEMO_TRAIN_STEPS if repo == "edm" else 0
    if train_steps and repo != "edm":
        raise DemoError("--train-steps: brief training is implemented for EDM; "
                        f"a {repo} demo model has random weights (drop --train-steps)")
    cond = {}
    if conditioning:
        if repo != "edm":
            raise DemoError(f"--conditioning: conditional demo models are built for edm, not {repo}")
        if conditioning not in CONDITIONING_PROPERTIES:
            raise DemoError(f"--conditioning {conditioning!r}: choose one of {', '.join(CONDITIONING_PROPERTIES)} "
                            "(EDM's conditional properties)")
        cond = dict(dataset="qm9_second_half", conditioning=[conditioning], context_node_nf=1,
                    include_charges=False, normalize_factors=[1, 8, 1])
        filter_n_atoms = 0
    args = tiny_args(repo, nf=nf, n_layers=n_layers, exp_name="stomax_demo", datadir=str(datadir),
                     batch_size=int(batch_size), filter_n_atoms=int(filter_n_atoms) or None, **cond)
    model, nodes_dist, _ = build_model(root, args, seed=seed, flavour=repo)
    losses = train(root, model, nodes_dist, args, train_steps, seed=seed, progress=progress) if train_steps else []
    path = save_model_dir(model, args, out)
    n_params = sum(p.numel() for p in model.parameters())
    return {"out": path, "repo": repo, "parameters": n_params, "train_steps": int(train_steps),
            "losses": losses, "files": sorted(p.name for p in path.iterdir())}


#: training steps of the demo property classifier by default (batches of 32; ~0.2 s a step on a CPU)
CLASSIFIER_TRAIN_STEPS = 200


def classifier_args(prop: str, *, nf: int = 32, n_layers: int = 2, batch_size: int = 32, lr: float = 1e-3,
                    **overrides) -> argparse.Namespace:
    """The ``argparse.Namespace`` EDM's ``qm9/property_prediction/main_qm9_prop.py`` pickles
    (its defaults: EGNN on ``qm9_first_half``, attention, no node attributes), shrunk."""
    a = dict(exp_name=f"stomax_demo_{prop}", batch_size=batch_size, epochs=1, no_cuda=True, seed=1,
             log_interval=20, test_interval=1, outf="outputs", lr=lr, nf=nf, attention=1, n_layers=n_layers,
             property=prop, num_workers=0, filter_n_atoms=None, charge_power=2, dataset="qm9_first_half",
             datadir="../../qm9/temp", remove_h=False, include_charges=True, node_attr=0, weight_decay=1e-16,
             save_path=1e-16, model_name="egnn", save_model=True, cuda=False, device="cpu")
    a.update(overrides)
    return argparse.Namespace(**a)


def write_classifier_demo(checkout, out, prop: str = "alpha", *, train_steps: int = CLASSIFIER_TRAIN_STEPS,
                          nf: int = 32, n_layers: int = 2, seed: int = 0, progress: bool = True) -> dict:
    """A property classifier in the layout of EDM's ``qm9/property_prediction`` (``OUT/args.pickle``
    + ``OUT/best_checkpoint.npy``, what ``eval_conditional_qm9.py --classifiers_path OUT`` loads):
    the checkout's own EGNN (``main_qm9_prop.get_model``) trained ``train_steps`` batches with its
    own ``train`` on the first half of QM9's training split, as EDM trains its classifiers."""
    import torch
    from tqdm.auto import tqdm

    from . import conditional
    from ._log import upstream_output

    if prop not in CONDITIONING_PROPERTIES:
        raise DemoError(f"--classifier {prop!r}: choose one of {', '.join(CONDITIONING_PROPERTIES)}")
    root = Path(checkout).expanduser()
    if not (root / "qm9" / "property_prediction" / "main_qm9_prop.py").is_file():
        raise DemoError(f"--checkout {checkout}: not an EDM checkout (no qm9/property_prediction/"
                        "main_qm9_prop.py); pass the repository root")
    args = classifier_args(prop, nf=nf, n_layers=n_layers)
    loaders = conditional.dataloaders(root, args)
    norms = conditional.property_norms(root, loaders, [prop], args.dataset)
    mean, mad = norms[prop]["mean"], norms[prop]["mad"]
    mod = conditional.prop_module(root)
    torch.manual_seed(seed)
    model = mod.get_model(args)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    constant = torch.optim.lr_scheduler.LambdaLR(opt, lambda epoch: 1.0)
    batches, losses = iter(loaders["train"]), []
    for _ in tqdm(range(int(train_steps)), desc="training the demo classifier", unit="step",
                  disable=not progress, dynamic_ncols=True):
        try:
            batch = next(batches)
        except StopIteration:
            batches = iter(loaders["train"])
            batch = next(batches)
        with upstream_output(os.devnull, "classifier step"):  # its own train(): one batch, one step
            losses.append(mod.train(model, 0, [batch], mean, mad, prop, "cpu", partition="train",
                                    optimizer=opt, lr_scheduler=constant, log_interval=10 ** 9))
    model.eval()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "args.pickle", "wb") as fh:
        pickle.dump(args, fh)
    torch.save(model.state_dict(), out / "best_checkpoint.npy")
    return {"out": out, "repo": "edm", "parameters": sum(p.numel() for p in model.parameters()),
            "train_steps": int(train_steps), "losses": losses, "property": prop,
            "files": sorted(p.name for p in out.iterdir())}


def write_geobfn_demo(checkout, out, *, hidden_nf: int = 32, n_layers: int = 2, seed: int = 0,
                      exp_name: str = "demo") -> dict:
    """A random-weight GeoBFN model in the layout its ``geobfn_train.py --test`` and stomax's
    geobfn adapter read: ``OUT/logs/<$LOGNAME>_geobfn/<exp_name>/checkpoints/last.ckpt`` (a
    Lightning checkpoint whose ``state_dict`` holds the ``dynamics.*`` weights) with its
    ``config.yaml`` beside it, plus ``OUT/bfn4molgen_demo.yaml``: the checkout's own
    ``configs/bfn4molgen.yaml`` with the demo's ``hidden_nf`` / ``n_layers`` (GeoBFN's script
    takes the network size from its config file)."""
    import re

    import torch
    import yaml
    from stomax_adapters import geobfn

    from ._log import upstream_output

    root = Path(checkout).expanduser()
    cfg_file = root / "configs" / "bfn4molgen.yaml"
    if not (root / "core" / "model" / "bfn" / "bfn_base.py").is_file() or not cfg_file.is_file():
        raise DemoError(f"--checkout {checkout}: not a GeoBFN checkout (no core/model/bfn/bfn_base.py or "
                        "configs/bfn4molgen.yaml); pass the repository root")
    base = geobfn.read_upstream_config(root)
    dyn = dict(base.get("dynamics") or {})
    dyn.update(hidden_nf=int(hidden_nf), n_layers=int(n_layers))
    with upstream_output(os.devnull, "import GeoBFN"):
        mod = geobfn.import_bfn_base(root)
    torch.manual_seed(seed)
    model = geobfn.build_model(
        mod.bfn4MolEGNN, int(dyn.get("in_node_nf", 16)), int(hidden_nf), n_layers=int(n_layers),
        sigma1_coord=float(dyn.get("sigma1_coord", 0.001)), sigma1_charges=float(dyn.get("sigma1_charges", 0.15)),
        bins=int(dyn.get("bins", 9)), beta1=float(dyn.get("beta1", 2.0)),
        sample_steps=int(dyn.get("sample_steps", 1000)), no_diff_coord=bool(dyn.get("no_diff_coord", False)),
        charge_discretised_loss=bool(dyn.get("charge_discretised_loss", True)),
        charge_clamp=bool(dyn.get("charge_clamp", True)), t_min=float(dyn.get("t_min", 1e-4)))
    out = Path(out)
    exp_dir = out / "logs" / f"{os.environ.get('LOGNAME', '')}_geobfn" / exp_name  # as its config's !ENV
    (exp_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
    ckpt = exp_dir / "checkpoints" / "last.ckpt"
    torch.save({"state_dict": {f"dynamics.{k}": v for k, v in model.state_dict().items()},
                "epoch": 0, "global_step": 0}, ckpt)
    (exp_dir / "config.yaml").write_text(yaml.safe_dump({"dataset": base.get("dataset") or {}, "dynamics": dyn}))
    text = cfg_file.read_text()
    text = re.sub(r"(?m)^(\s*hidden_nf:\s*)\S+", rf"\g<1>{int(hidden_nf)}", text, count=1)
    text = re.sub(r"(?m)^(\s*n_layers:\s*)\S+", rf"\g<1>{int(n_layers)}", text, count=1)
    (out / "bfn4molgen_demo.yaml").write_text(text)
    return {"out": exp_dir, "checkpoint": ckpt, "config_file": out / "bfn4molgen_demo.yaml", "repo": "geobfn",
            "parameters": sum(p.numel() for p in model.parameters()), "train_steps": 0, "losses": [],
            "files": ["checkpoints/last.ckpt", "config.yaml"]}


try:
    import click
except ImportError:  # pragma: no cover - click is a dependency
    click = None

if click is not None:
    @click.command("demo-model", context_settings={"help_option_names": ["-h", "--help"]})
    @click.option("--repo", type=click.Choice(REPOS), default=None,
                  help="Which upstream codebase (required, except with --classifier: EDM's).")
    @click.option("--checkout", type=click.Path(file_okay=False, exists=True), default=None,
                  help="The upstream repository root [default: $STOMAX_<REPO>_REPO].")
    @click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True,
                  help="Model directory to write (EDM/UniGEM: args.pickle, generative_model_ema.npy, "
                       "generative_model.npy; GeoBFN: the work directory that gets logs/<$LOGNAME>_geobfn/demo/ "
                       "and bfn4molgen_demo.yaml).")
    @click.option("--train-steps", type=click.IntRange(min=0), default=None,
                  help=f"Train this many steps on QM9 with the checkout's own loss (EDM; ~0.1 s a step on "
                       f"a CPU); 0 = random weights [default: {DEMO_TRAIN_STEPS} for edm (random EDM "
                       f"weights overflow under StoMax), 0 for unigem].")
    @click.option("--filter-n-atoms", type=click.IntRange(min=0), default=DEMO_FILTER_N_ATOMS, show_default=True,
                  help="EDM's args.filter_n_atoms: eval_analyze.py's NLL pass reads only the molecules of "
                       "this size (seconds instead of minutes on a CPU); 0 = all.  Sampling is unaffected.")
    @click.option("--nf", type=click.IntRange(min=1), default=32, show_default=True, help="Hidden features.")
    @click.option("--layers", "n_layers", type=click.IntRange(min=1), default=2, show_default=True,
                  help="EGNN layers.")
    @click.option("--seed", type=int, default=0, show_default=True)
    @click.option("--datadir", default="qm9/temp", show_default=True,
                  help="args.datadir: where eval_analyze.py reads qm9/{train,valid,test}.npz, relative to "
                       "the directory it runs in (write them with stomax data qm9 --edm-layout --out DATADIR).")
    @click.option("--conditioning", type=click.Choice(CONDITIONING_PROPERTIES), default=None,
                  help="EDM: a model conditioned on this QM9 property, as main_qm9.py --conditioning PROP "
                       "--dataset qm9_second_half writes it (for eval_conditional_qm9.py and stomax bench).")
    @click.option("--classifier", "classifier", type=click.Choice(CONDITIONING_PROPERTIES), default=None,
                  help="Instead of a generative model: a property classifier of EDM's "
                       "qm9/property_prediction (args.pickle + best_checkpoint.npy) briefly trained with its "
                       f"own code ({CLASSIFIER_TRAIN_STEPS} steps of 32 molecules by default, or --train-steps; ~0.2 s a step).")
    @click.option("--progress/--no-progress", default=True, show_default=True)
    def demo_command(repo, checkout, out_dir, train_steps, filter_n_atoms, nf, n_layers, seed, datadir,
                     conditioning, classifier, progress):
        """Write a small EDM / UniGEM / GeoBFN model (random or briefly trained weights) in the
        upstream's own output layout, built with the checkout's own code, to try `stomax patch` with
        the upstream's own scripts (EDM: eval_analyze.py) or `stomax bench --model edm:OUT`.  Its
        molecules are not meant to be good."""
        import os

        if classifier is not None:
            if repo not in (None, "edm") or conditioning:
                raise click.UsageError("--classifier writes an EDM property classifier: drop --repo/--conditioning")
            repo = "edm"
        elif repo is None:
            raise click.UsageError("--repo is needed (edm, unigem or geobfn), or --classifier PROP")
        if checkout is None:
            var = f"STOMAX_{repo.upper()}_REPO"
            checkout = os.environ.get(var)
            if not checkout:
                raise click.UsageError(f"--checkout DIR is needed (or set {var}): the {repo} repository root")
        try:
            if classifier is not None:
                res = write_classifier_demo(checkout, out_dir, classifier, nf=nf, n_layers=n_layers, seed=seed,
                                            progress=progress,
                                            **({} if train_steps is None else {"train_steps": train_steps}))
                click.echo(f"wrote an edm {classifier} property classifier ({res['parameters']:,} parameters, "
                           f"trained {res['train_steps']} steps, L1 loss {res['losses'][0]:.3f} -> "
                           f"{res['losses'][-1]:.3f} in units of the mean absolute deviation) to {res['out']}: "
                           f"{', '.join(res['files'])}")
                return
            res = write_demo_model(repo, checkout, out_dir, train_steps=train_steps, nf=nf, n_layers=n_layers,
                                   seed=seed, datadir=datadir, filter_n_atoms=filter_n_atoms,
                                   conditioning=conditioning, progress=progress)
        except StomaxError as exc:
            raise click.ClickException(str(exc)) from exc
        how = (f"trained {res['train_steps']} steps (loss {res['losses'][0]:.3f} -> {res['losses'][-1]:.3f})"
               if res["train_steps"] else "random weights")
        what = f"conditioned on {conditioning}, " if conditioning else ""
        click.echo(f"wrote a {repo} demo model ({what}{res['parameters']:,} parameters, {how}) to {res['out']}: "
                   f"{', '.join(res['files'])}")
        if conditioning:
            click.echo(f"try: stomax bench --model edm:{res['out']} --checkout {checkout} --n-samples 10 --steps 50 "
                       f"--classifier CLASSIFIER_DIR (stomax demo-model --classifier {conditioning} --out CLASSIFIER_DIR)")
            return
        if repo == "geobfn":
            click.echo(f"try: stomax bench --model geobfn:{res['out']} --checkout {checkout} --n-samples 10 --steps 50\n"
                       f" or, from {out_dir} (with dataset/qm9/*.npz: stomax data qm9 --edm-layout --out dataset): "
                       f"stomax run --repo geobfn --sampler stomax -- python {checkout}/geobfn_train.py "
                       f"--config_file {res['config_file']} --test --no_wandb --exp_name demo --sample_steps 50 "
                       f"--eval_data_num 10")
            return
        click.echo(f"try: stomax bench --model {repo}:{res['out']} --checkout {checkout} --n-samples 10 --steps 50\n"
                   f" or: stomax patch --repo {repo} --path {checkout} --sampler stomax, then the checkout's own "
                   f"python eval_analyze.py --model_path {res['out']} --n_samples 10 (from a directory with "
                   f"{datadir}/qm9/*.npz: stomax data qm9 --edm-layout --out {datadir})")
