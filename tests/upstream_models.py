"""Tiny random-weight EDM / UniGEM models built with an upstream checkout's own code (test
fixtures; the upstream code is imported from the checkout at run time, never copied)."""
from __future__ import annotations

from pathlib import Path

from stomax.compat import import_checkout, stand_ins

# ------------------------------------------------------------------ tiny random-weight models

def tiny_args(flavour: str = "edm", dataset: str = "qm9", *, nf: int = 32, n_layers: int = 2,
              timesteps: int = 1000, **overrides):
    """An ``argparse.Namespace`` like the ``args.pickle`` EDM's / UniGEM's ``main_qm9.py`` writes
    (their published settings: polynomial_2 schedule, precision 1e-5, l2 loss, norm [1, 4, 10],
    EMA), shrunk to ``nf`` x ``n_layers``.  ``dataset="geom"`` gives the GEOM-Drugs settings
    (no charges).  UniGEM: the README's DGAP model with the atom-type and property heads."""
    import argparse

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
    from ``torch.manual_seed(seed)``); returns ``(model, nodes_dist, dataset_info)``."""
    import contextlib
    import io

    import torch

    with stand_ins():
        models, datasets_config = import_checkout(checkout, ["qm9.models", "configs.datasets_config"])
    info = datasets_config.get_dataset_info(args.dataset, args.remove_h)
    torch.manual_seed(seed)
    with contextlib.redirect_stdout(io.StringIO()):  # upstream prints its whole schedule
        model, nodes_dist, _ = models.get_model(args, torch.device("cpu"), info, None)
    model.eval()
    return model, nodes_dist, info


def save_model_dir(model, args, out) -> Path:
    """Write ``out/args.pickle`` + ``generative_model_ema.npy`` + ``generative_model.npy`` (torch.save
    state dicts, the names ``eval_analyze.py`` loads)."""
    import pickle

    import torch

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "args.pickle", "wb") as fh:
        pickle.dump(args, fh)
    torch.save(model.state_dict(), out / "generative_model_ema.npy")
    torch.save(model.state_dict(), out / "generative_model.npy")
    return out
