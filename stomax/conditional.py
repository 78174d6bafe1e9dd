"""Property-conditioned EDM-family models (EDM's ``--conditioning alpha``; its Table 3).

Everything upstream-specific goes through the user's checkout, as EDM's own
``eval_conditional_qm9.py`` does it:

* :func:`dataloaders` -- the checkout's ``qm9.dataset.retrieve_dataloaders`` on QM9 in EDM's
  file layout (written once by stomax into its cache: no download), so the model's property
  distribution (``qm9.models.DistributionProperty``) and its normaliser
  (``qm9.utils.compute_mean_mad``) are the upstream's own;
* :func:`draw_targets` -- the target property of molecule ``i`` of a run from its own
  generator seeded by ``(seed, i)`` (like the atom counts, :func:`stomax.noise.draw_num_atoms`),
  by the rule of ``DistributionProperty.sample``: a histogram bin of the molecules with that
  atom count, then a uniform value in the bin;
* :func:`load_classifier` / :func:`classifier_mae` -- a property classifier trained with EDM's
  ``qm9/property_prediction`` (``args.pickle`` + ``best_checkpoint.npy``), built with the
  checkout's ``main_qm9_prop.get_model`` and scored with its ``test`` (the L1 loss of
  ``mad * pred + mean`` against the target: the MAE in the property's units).
"""
from __future__ import annotations

import contextlib
import copy
import os
import pickle
import sys
from pathlib import Path

import numpy as np
import torch

from .errors import AdapterError, StomaxError

#: molecules per classifier call
CLASSIFIER_BATCH = 100
#: the generator's dataset EDM's conditional models are trained on, and the L-bound's molecules
SECOND_HALF = "qm9_second_half"
#: EDM's Table 3 properties and their units (alpha: Bohr^3; energies: meV in the table, eV in
#: EDM's data after its qm9_to_eV conversion; mu: Debye; Cv: cal/mol K)
UNITS = {"alpha": "Bohr^3", "gap": "eV", "homo": "eV", "lumo": "eV", "mu": "D", "Cv": "cal/mol K"}


class ConditionalError(StomaxError, ValueError):
    """A conditional model, its targets or a property classifier cannot be used as given."""


def target_key(prop: str) -> str:
    """The array / SDF property holding molecule targets: ``stomax_target_<property>`` in an
    SDF, ``target_<property>`` in a shard."""
    return f"target_{prop}"


def conditioning(args) -> list[str]:
    """The properties an upstream model is conditioned on (``args.conditioning``)."""
    return list(getattr(args, "conditioning", None) or [])


def edm_layout_dir() -> Path:
    """QM9 in EDM's file layout (``DIR/qm9/{train,valid,test}.npz``) under stomax's cache,
    written on first use (EDM's split, from the installed QM9 files; no SMILES pickle)."""
    from .data.qm9 import cache_dir, write_edm_layout

    out = cache_dir() / "edm-layout"
    write_edm_layout(out, smiles=False)
    return out


def dataloaders(checkout, args, dataset: str | None = None) -> dict:
    """The checkout's own ``qm9.dataset.retrieve_dataloaders(args)`` for ``dataset`` (default
    ``args.dataset``), reading :func:`edm_layout_dir` instead of ``args.datadir``."""
    from ._log import upstream_output
    from .compat import import_checkout

    cfg = copy.copy(args)
    cfg.datadir = str(edm_layout_dir())
    if dataset is not None:
        cfg.dataset = dataset
    for key, value in (("num_workers", 0), ("filter_n_atoms", None), ("include_charges", False),
                       ("remove_h", False), ("batch_size", CLASSIFIER_BATCH)):
        if not hasattr(cfg, key):
            setattr(cfg, key, value)
    cfg.num_workers = 0
    with upstream_output(os.devnull, "QM9 dataloaders"):
        (ds,) = import_checkout(checkout, ["qm9.dataset"])
        loaders, _ = ds.retrieve_dataloaders(cfg)
    return loaders


def property_norms(checkout, loaders, properties, dataset: str) -> dict:
    """``{property: {"mean", "mad"}}`` by the checkout's ``qm9.utils.compute_mean_mad`` (what
    the generator is normalised with), or for ``qm9_first_half`` (the classifiers' set) its
    ``compute_mean_mad_from_dataloader`` on the validation split, as ``main_qm9_prop.py`` does."""
    from .compat import import_checkout

    (utils,) = import_checkout(checkout, ["qm9.utils"])
    if dataset in ("qm9", SECOND_HALF):
        return utils.compute_mean_mad(loaders, list(properties), dataset)
    return utils.compute_mean_mad_from_dataloader(loaders["valid"], list(properties))


def draw_targets(prop_dist, n_atoms, seed: int, indices) -> tuple[torch.Tensor, dict]:
    """Targets of molecules ``indices`` (atom counts ``n_atoms``): ``(context, values)`` with
    ``context`` the (B, n_properties) normalised tensor upstream's ``qm9.sampling.sample``
    takes and ``values`` ``{property: (B,) float64 array}`` in the property's units.  Each
    molecule draws from its own generator (:func:`stomax.noise.molecule_seed`), so its target
    does not depend on batching."""
    from .noise import molecule_seed

    props = list(prop_dist.properties)
    ctx = np.zeros((len(indices), len(props)), dtype=np.float64)
    values = {p: np.zeros(len(indices), dtype=np.float64) for p in props}
    for k, (i, n) in enumerate(zip(indices, np.asarray(n_atoms).tolist())):
        rng = np.random.default_rng([molecule_seed(seed, int(i)), 0x7A26E7])
        for j, p in enumerate(props):
            dist = prop_dist.distributions[p].get(int(n))
            if dist is None:
                raise ConditionalError(f"the model's {p} distribution has no molecules of {n} atoms "
                                       "(its training split lacks them); nothing to condition on")
            probs = dist["probs"].probs.double().cpu().numpy()
            lo, hi = (float(v) for v in dist["params"])
            b = min(int(np.searchsorted(np.cumsum(probs), rng.random(), side="right")), len(probs) - 1)
            left = b / len(probs) * (hi - lo) + lo
            right = (b + 1) / len(probs) * (hi - lo) + lo
            v = rng.random() * (right - left) + left
            norm = prop_dist.normalizer[p]
            values[p][k] = v
            ctx[k, j] = (v - float(norm["mean"])) / float(norm["mad"])
    return torch.from_numpy(ctx).float(), values


# ---------------------------------------------------------------------------- the classifier

@contextlib.contextmanager
def _kept_sys_path():
    """``main_qm9_prop`` appends ``../../`` to ``sys.path`` when imported: undone after."""
    before = list(sys.path)
    try:
        yield
    finally:
        sys.path[:] = before


def prop_module(checkout):
    """The checkout's ``qm9.property_prediction.main_qm9_prop``."""
    from .compat import import_checkout

    with _kept_sys_path():
        (mod,) = import_checkout(checkout, ["qm9.property_prediction.main_qm9_prop"])
    return mod


def load_classifier(checkout, path, device: str = "cpu"):
    """A property classifier of EDM's ``qm9/property_prediction`` (``DIR/args.pickle`` +
    ``DIR/best_checkpoint.npy``), built as ``eval_conditional_qm9.get_classifier`` does;
    returns ``(model, args)``."""
    path = Path(path).expanduser()
    missing = [f for f in ("args.pickle", "best_checkpoint.npy") if not (path / f).is_file()]
    if missing:
        raise ConditionalError(f"--classifier {path}: not a property classifier of EDM's "
                               f"qm9/property_prediction (no {', '.join(missing)}); write one with "
                               "`stomax demo-model --classifier alpha --out DIR`")
    if checkout is None:
        raise AdapterError("--classifier needs the EDM checkout its code comes from: pass --checkout DIR "
                           "or set STOMAX_EDM_REPO")
    with open(path / "args.pickle", "rb") as fh:
        args = pickle.load(fh)
    args.device = device
    args.model_name = "egnn"
    mod = prop_module(checkout)
    model = mod.get_model(args)
    model.load_state_dict(torch.load(path / "best_checkpoint.npy", map_location="cpu"))
    model.to(device)
    model.eval()
    return model, args


def batches(arrays: dict, prop: str, values, batch_size: int = CLASSIFIER_BATCH, device: str = "cpu",
            n_types: int = 5):
    """Batches in the format the classifier's ``train`` / ``test`` read (what
    ``eval_conditional_qm9.DiffusionDataloader`` yields): positions, atom_mask, edge_mask,
    one_hot and the property."""
    pos, types, mask = arrays["positions"], arrays["atom_types"], arrays["node_mask"]
    for a in range(0, len(pos), batch_size):
        m = torch.as_tensor(np.asarray(mask[a:a + batch_size]), dtype=torch.bool)
        bs, n = m.shape
        edge = m.unsqueeze(1) & m.unsqueeze(2) & ~torch.eye(n, dtype=torch.bool).unsqueeze(0)
        t = torch.as_tensor(np.asarray(types[a:a + batch_size]), dtype=torch.long).clamp(0, n_types - 1)
        yield {"positions": torch.as_tensor(np.asarray(pos[a:a + batch_size]), dtype=torch.float32).to(device),
               "atom_mask": m.to(device), "edge_mask": edge.reshape(bs * n * n, 1).to(device),
               "one_hot": (torch.nn.functional.one_hot(t, n_types).bool() & m.unsqueeze(2)).to(device),
               prop: torch.as_tensor(np.asarray(values[a:a + batch_size]), dtype=torch.float32).to(device)}


def classifier_mae(checkout, classifier, arrays: dict, prop: str, values, norms: dict,
                   device: str = "cpu") -> dict:
    """MAE of ``classifier`` on the molecules ``arrays`` against ``values`` (property units),
    by the checkout's own ``main_qm9_prop.test``.  Molecules with non-finite coordinates are
    left out (counted in ``n_excluded``)."""
    from ._log import upstream_output

    pos = np.asarray(arrays["positions"])
    keep = np.isfinite(pos.reshape(len(pos), -1)).all(axis=1)
    n = int(keep.sum())
    out = {"n": n, "n_excluded": int(len(pos) - n), "mae": None}
    if n == 0:
        return out
    sub = {k: np.asarray(arrays[k])[keep] for k in ("positions", "atom_types", "node_mask")}
    mod = prop_module(checkout)
    mean, mad = norms[prop]["mean"], norms[prop]["mad"]
    loader = list(batches(sub, prop, np.asarray(values)[keep], device=device))
    with torch.no_grad(), upstream_output(os.devnull, "classifier"):
        mae = mod.test(classifier, 0, loader, mean, mad, prop, device, 10 ** 9)
    out["mae"] = float(mae)
    return out


def real_molecules(loaders, split: str = "train", n: int | None = None, seed: int = 0,
                   properties=()) -> tuple[dict, dict]:
    """Molecules of ``loaders[split]`` (the checkout's dataloaders, EDM's units) as molecule
    arrays and ``{property: values}``: ``n`` random ones (seeded) or all."""
    data = loaders[split].dataset.data
    total = len(data["num_atoms"])
    idx = np.arange(total) if n is None or n >= total else \
        np.sort(np.random.default_rng(seed).choice(total, size=n, replace=False))
    mask = (data["charges"][idx] > 0).numpy()
    arrays = {"positions": data["positions"][idx].numpy().astype(np.float32),
              "atom_types": data["one_hot"][idx].float().argmax(-1).numpy() * mask,
              "node_mask": mask}
    return arrays, {p: data[p][idx].double().numpy() for p in properties}


class PropertyMAE:
    """A property classifier for ``stomax bench --classifier DIR``: ``scorer(arrays)`` is the
    MAE of a row's molecules against their stored targets (None when the row's model is not
    conditioned on the classifier's property); :meth:`lower_bound` the MAE on real molecules
    (EDM's "L-bound": molecules of the second half of QM9's training split with their true
    property; EDM's classifiers are trained on the first half)."""

    def __init__(self, checkout, path, device: str = "cpu"):
        import argparse

        from ._io import sha256_file

        self.checkout, self.device = checkout, device
        self.model, self.args = load_classifier(checkout, path, device)
        self.property = str(self.args.property)
        self.id = f"{self.property}:{sha256_file(Path(path).expanduser() / 'best_checkpoint.npy')}"
        self.loaders = dataloaders(checkout, argparse.Namespace(dataset=SECOND_HALF), SECOND_HALF)
        self.norms = property_norms(checkout, self.loaders, [self.property], SECOND_HALF)

    @property
    def column(self) -> str:
        return f"MAE({self.property})"

    def __call__(self, arrays: dict) -> dict | None:
        key = target_key(self.property)
        if key not in arrays:
            return None
        return {"property": self.property,
                **classifier_mae(self.checkout, self.model, arrays, self.property, arrays[key], self.norms,
                                 self.device)}

    def lower_bound(self, n: int | None, seed: int = 0) -> dict:
        arrays, values = real_molecules(self.loaders, "train", n, seed, [self.property])
        res = classifier_mae(self.checkout, self.model, arrays, self.property, values[self.property],
                             self.norms, self.device)
        return {"property": self.property, **res,
                "source": f"{SECOND_HALF} train split, {res['n']} random molecules (seed {seed}), their "
                          "true property"}
