"""stomax adapter for GeoBFN (AlgoMole/GeoBFN, ``core/model/bfn/bfn_base.py``).

GeoBFN's whole sampling loop is ``bfn4MolEGNN.forward(n_nodes, edge_index, sample_steps=None,
edge_attr=None, segment_ids=None)``; the patch replaces it, same signature and return value
(the list of ``(coords, charge)`` x0 predictions, one per step plus the final t = 1 call), with
:func:`stomax.loop.sample` over the joint state ``[coordinates | charge]`` (two continuous BFN
variables, sigma1 = ``sigma1_coord`` and ``sigma1_charges``; the BFN mapping, the t = 0 traps
and the options ``first_step`` / ``clamp_sender`` / ``grid`` are in :mod:`stomax.bfn`).  What
stays native: the all-zero prior, the network ``interdependency_modeling`` at ``max(t, t_min)``,
the +-10 clamp and zero-CoM projection of the input means at the top of every step
(``before_step``), the nearest-bin-centre charge decode, the final t = 1 call, and for
``default`` the +-10 clamp of the coordinate sender sample (``shape_noise``) and the RNG order
(coordinate noise, then charge noise).

Upstream quirks, handled inside :meth:`GeoBFNAdapter.runtime` (the upstream files stay
untouched; everything is restored after the block): a pure-torch ``torch_scatter`` and
import-only ``torch_geometric`` / ``torchdiffeq`` / ``absl`` where they are missing; the
hard-coded ``device="cuda"`` / ``linspace(device="cuda:0")`` of ``__init__`` on the CPU without
CUDA; ``torch.load`` defaulting to ``weights_only=False`` (Lightning checkpoints pickle their
config: trusted files only); ``Axes3D.w_xaxis`` (gone in matplotlib 3.8) for its plotting.
GeoBFN's own scripts need the real ``torch_geometric``, ``pytorch_lightning``, ``absl-py``,
``torchdiffeq``; for training the real ``torch_scatter``.
"""
from __future__ import annotations

import contextlib
import importlib
import sys
import types
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from stomax import loop
from stomax.adapter import Adapter, LoadedModel, PatchPoint
from stomax.errors import AdapterError
from stomax.evaluate.tables import QM9_DECODER
from stomax.noise import FlatNoise, draw_num_atoms

from stomax import bfn
from stomax import compat

__all__ = ["GeoBFNAdapter", "ADAPTER", "geobfn_forward", "import_bfn_base", "build_model"]

MODULE = "core.model.bfn.bfn_base"
MODULE_FILE = "core/model/bfn/bfn_base.py"
CLASS = "bfn4MolEGNN"
#: the state a patched forward runs on: coordinates (3 channels), then the scalar charge (1)
WIDTHS = (3, 1)


def _charge_x0(model, k_hat: torch.Tensor) -> torch.Tensor:
    """The charge variable's x0_hat: the bin centre nearest to the predicted expectation
    (``charge_discretised_loss``), else the continuous prediction -- as upstream does."""
    if not model.charge_discretised_loss:
        return k_hat
    k_c = model.K_c.unsqueeze(-1).unsqueeze(0)
    e_k_hat = (k_hat * k_c).sum(dim=1, keepdim=True)
    return model.K_c[(e_k_hat - k_c).abs().argmin(dim=1)]


def _clamp(x: torch.Tensor) -> torch.Tensor:
    return torch.clamp(x, min=-bfn.CLAMP, max=bfn.CLAMP)


def geobfn_forward(model, active, n_nodes, edge_index, sample_steps=None, edge_attr=None,
                   segment_ids=None):
    """``bfn4MolEGNN.forward`` through :func:`stomax.loop.sample`: the state is
    ``[coordinates | charge]`` (n_nodes, 4), each step's input means are clamped to +-10 and
    the coordinates projected (native), and the list of ``(coords, charge)`` x0 predictions is
    returned as upstream does (one per step plus the final t = 1 call)."""
    sampler, options = active.sampler, active.options
    bfn.refuse_edm_variance(sampler)
    device = model.device
    if segment_ids is None:
        segment_ids = torch.zeros(n_nodes, dtype=torch.long, device=device)
    grid = bfn.bfn_grid(options, model.sample_steps if sample_steps is None else sample_steps,
                        (bfn.as_float(model.sigma1_coord), bfn.as_float(model.sigma1_charges)), sampler)

    n_mol = int(segment_ids.max()) + 1 if n_nodes else 0  # once per chain (the one read of the ids)
    project = bfn.segment_projection(model, segment_ids, n_mol)
    clamp = options.get("clamp_sender", sampler.native)
    chain = loop.Chain(
        model, sampler,
        noise=bfn.split_noise(FlatNoise(active.rng, active.seed, segment_ids, active.molecules_seen), WIDTHS),
        context={"edge_index": edge_index, "edge_attr": edge_attr, "segment_ids": segment_ids},
        before_step=lambda x: torch.cat([project(_clamp(x[:, :3])), _clamp(x[:, 3:])], dim=1),
        shape_noise=(bfn.clamp_sender if clamp else bfn.project_noise)(project),
        first_step=bfn.first_step_rule(options))
    theta_traj = []
    x = torch.zeros((n_nodes, sum(WIDTHS))).to(device)
    state = loop.ChainState(check_every=options.get("check_every", loop.CHECK_EVERY))
    x = loop.sample(chain, x, grid, state=state, callback=lambda info: theta_traj.append(
        (info.prediction.x0[:, :3], info.prediction.x0[:, 3:])))
    active.nfe = state.nfe + ADAPTER.final_calls  # the final t = 1 call below
    mu_pos, mu_charge = _clamp(x[:, :3]).contiguous(), _clamp(x[:, 3:]).contiguous()
    mu_pos_final, k_hat_final = model.interdependency_modeling(
        time=torch.ones((n_nodes, 1)).to(device), mu_charge_t=mu_charge, mu_pos_t=mu_pos,
        gamma_coord=1 - model.sigma1_coord ** 2, gamma_charge=1 - model.sigma1_charges ** 2,
        edge_index=edge_index, edge_attr=edge_attr, segment_ids=segment_ids)
    theta_traj.append((mu_pos_final, _charge_x0(model, k_hat_final)))
    bfn.warn_if_collapsed(mu_pos, sampler)
    active.molecules_seen += n_mol
    return theta_traj



# ------------------------------------------------------------------ importing upstream

def import_bfn_base(checkout) -> types.ModuleType:
    """Import GeoBFN's ``core.model.bfn.bfn_base`` from ``checkout`` (one clear error if it fails;
    missing compiled dependencies are stood in for while importing)."""
    root = ADAPTER.verify_checkout(Path(checkout))
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    with compat.stand_ins() as standins:
        try:
            return importlib.import_module(MODULE)
        except Exception as exc:  # noqa: BLE001 - turned into one clear message
            raise AdapterError(
                f"cannot import GeoBFN's {MODULE} from {root}: {type(exc).__name__}: {exc}. "
                "GeoBFN needs torch, torch_scatter (stood in by stomax if missing), torch_geometric, "
                "torchdiffeq and absl-py: `pip install torch_geometric torchdiffeq absl-py` and "
                "`pip install torch_scatter -f https://data.pyg.org/whl/torch-<version>+cpu.html`"
                + (f" (stand-ins in use: {', '.join(standins)})" if standins else "")) from exc


def build_model(cls, *args, **kwargs):
    """Construct ``cls`` (``bfn4MolEGNN``) so that it also works without CUDA: a ``device`` of
    ``cuda`` (the upstream default) becomes ``cpu`` and the hard-coded ``cuda:0`` linspace is
    built on the CPU.  With CUDA available this is plain ``cls(*args, **kwargs)``."""
    args, kwargs = _cpu_device(args, kwargs)
    with compat.cuda_on_cpu():
        return cls(*args, **kwargs)


# ------------------------------------------------------------------------ the adapter

@dataclass
class GeoBFNModel(LoadedModel):
    """A GeoBFN checkpoint with the dataset facts its config records."""

    atomic_nb: list = field(default_factory=lambda: [1, 6, 7, 8, 9])
    remove_h: bool = False
    n_node_histogram: list = field(default_factory=list)
    pos_normalizer: float = 2.0


class GeoBFNAdapter(Adapter):
    name = "geobfn"
    summary = ("GeoBFN (AlgoMole/GeoBFN): bfn4MolEGNN.forward, coordinates + charge as continuous "
               "BFNs in x0-form; native = markov + posterior with the +-10 sender clamp")
    module = MODULE
    module_file = MODULE_FILE
    patch_class = CLASS
    patch_markers = ("class bfn4MolEGNN(", "def interdependency_modeling(",
                     "self, n_nodes, edge_index, sample_steps=None, edge_attr=None, segment_ids=None",
                     "def zero_center_of_mass(")
    checkout_markers = ("geobfn_train.py", MODULE_FILE, "configs/bfn4molgen.yaml")
    options = dict(bfn.BFN_OPTIONS)

    def check_options(self, options: dict) -> dict:
        return bfn.check_options(super().check_options(options))

    def claims(self, target) -> bool:
        cls = target if isinstance(target, type) else type(target)
        return isinstance(cls, type) and any(
            c.__name__ == CLASS and c.__module__.endswith("bfn_base") for c in cls.__mro__)

    def runtime(self):
        stack = contextlib.ExitStack()
        for shim in (compat.stand_ins(), compat.cuda_on_cpu(), compat.trusted_torch_load(),
                     compat.matplotlib_compat()):
            stack.enter_context(shim)
        return stack

    # ------------------------------------------------------------------------ hooks
    def schedule(self, model, t):
        """Per channel of the ``[coordinates | charge]`` state: ``(mu_t, sigma_t)`` as (1, 4)
        tensors, coordinates with ``sigma1_coord``, the charge with ``sigma1_charges``."""
        s1c, s1h = bfn.as_float(model.sigma1_coord), bfn.as_float(model.sigma1_charges)
        return bfn.joint_schedule([(3, lambda u: bfn.bfn_schedule(u, s1c)),
                                   (1, lambda u: bfn.bfn_schedule(u, s1h))])(bfn.as_float(t))

    def predict_eps(self, model, x_t, t, context):
        """x0 of ``[coordinates | charge]`` (n_nodes, 4) at BFN time ``t`` (the network sees
        ``max(t, t_min)``); ``context``: ``edge_index``, ``segment_ids``, ``edge_attr``."""
        n = x_t.shape[0]
        t_net = torch.clamp(torch.ones((n, 1)).to(x_t.device) * bfn.as_float(t), min=model.t_min)
        coord_pred, k_hat = model.interdependency_modeling(
            time=t_net, mu_charge_t=x_t[:, 3:].contiguous(), mu_pos_t=x_t[:, :3].contiguous(),
            gamma_coord=1 - torch.pow(model.sigma1_coord, 2 * t_net),
            gamma_charge=1 - torch.pow(model.sigma1_charges, 2 * t_net),
            edge_index=context["edge_index"], edge_attr=context.get("edge_attr"),
            segment_ids=context.get("segment_ids"), inference=True)
        return loop.Prediction(x0=torch.cat([coord_pred, _charge_x0(model, k_hat)], dim=1))

    # ---------------------------------------------------------------------- patching
    def patch_points(self, target) -> list[PatchPoint]:
        if not self.claims(target):
            raise AdapterError(f"the geobfn adapter patches {CLASS}, not {target!r}")

        def build(native, active):
            def forward(self, n_nodes, edge_index, sample_steps=None, edge_attr=None, segment_ids=None):
                return geobfn_forward(self, active(), n_nodes, edge_index, sample_steps=sample_steps,
                                      edge_attr=edge_attr, segment_ids=segment_ids)
            return forward

        points = [PatchPoint(target, "forward", build)]
        if isinstance(target, type):  # upstream's default device="cuda" works without CUDA
            points.append(PatchPoint(target, "__init__", _cpu_init))
        return points

    # ------------------------------------------------------------------- bench hooks
    def load_model(self, model_path=None, checkout=None, device: str = "cpu") -> GeoBFNModel:
        """``model_path``: a GeoBFN Lightning checkpoint (``.ckpt``) or its experiment directory
        (``logs/<project>/<exp>`` with ``config.yaml`` and ``checkpoints/last*.ckpt``);
        ``checkout``: the GeoBFN repository root (needed for the code and default config)."""
        import yaml

        from stomax._io import sha256_file

        if checkout is None:
            raise AdapterError("the geobfn adapter needs the GeoBFN repository root: pass --checkout DIR "
                               "(Python: checkout=) or set STOMAX_GEOBFN_REPO")
        if model_path is None:
            raise AdapterError("the geobfn adapter needs a GeoBFN .ckpt file or experiment directory")
        mod = import_bfn_base(checkout)
        path = Path(model_path).expanduser().resolve()
        if path.is_dir():
            cands = sorted((path / "checkpoints").glob("last*.ckpt")) or sorted(path.glob("**/*.ckpt"))
            if not cands:
                raise AdapterError(f"no .ckpt file under {path}")
            ckpt_path = cands[-1]
        elif path.is_file():
            ckpt_path = path
        else:
            raise AdapterError(f"{path} does not exist: pass a GeoBFN .ckpt file or experiment directory")
        cfg_file = next((p / "config.yaml" for p in [ckpt_path.parent, *ckpt_path.parents][:3]
                         if (p / "config.yaml").is_file()), None)
        cfg = yaml.safe_load(cfg_file.read_text()) if cfg_file else {}
        base = read_upstream_config(checkout)
        for section in ("dataset", "dynamics"):
            cfg[section] = {**(base.get(section) or {}), **(cfg.get(section) or {})}
        dyn, ds = cfg["dynamics"], cfg["dataset"]
        ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        state = ckpt.get("state_dict", ckpt)
        state = {k[len("dynamics."):]: v for k, v in state.items() if k.startswith("dynamics.")} or state
        module = build_model(
            getattr(mod, CLASS), int(dyn.get("in_node_nf", 16)), int(dyn.get("hidden_nf", 256)), device=device,
            n_layers=int(dyn.get("n_layers", 9)), sigma1_coord=float(dyn.get("sigma1_coord", 0.001)),
            sigma1_charges=float(dyn.get("sigma1_charges", 0.15)), bins=int(dyn.get("bins", 9)),
            beta1=float(dyn.get("beta1", 2.0)), sample_steps=int(dyn.get("sample_steps", 1000)),
            no_diff_coord=bool(dyn.get("no_diff_coord", False)),
            charge_discretised_loss=bool(dyn.get("charge_discretised_loss", True)),
            charge_clamp=bool(dyn.get("charge_clamp", True)), t_min=float(dyn.get("t_min", 1e-4)))
        module.load_state_dict(state)
        module.eval()
        compat.place(module, compat.cuda_to_cpu(device))
        describe = {"checkpoint": str(ckpt_path), "checkpoint_sha256": sha256_file(ckpt_path),
                    "upstream_commit": compat.git_commit(checkout), "dataset": ds.get("name", "qm9"),
                    "atom_decoder": list(ds.get("atom_decoder", QM9_DECODER)),
                    "sigma1_coord": bfn.as_float(module.sigma1_coord),
                    "sigma1_charges": bfn.as_float(module.sigma1_charges),
                    "native_sample_steps": int(module.sample_steps)}
        return GeoBFNModel(self, module, dataset=describe["dataset"], describe=describe,
                           atomic_nb=list(ds.get("atomic_nb", [1, 6, 7, 8, 9])),
                           remove_h=bool(ds.get("remove_h", False)),
                           n_node_histogram=list(ds.get("n_node_histogram") or []),
                           pos_normalizer=float(ds.get("normalizer_dict", {}).get("pos", 2.0)))

    def sample_molecules(self, model, n_samples: int, sampler, *, n_steps=None, seed: int = 0,
                         first_index: int = 0, batch_size: int = 100, progress=None,
                         rng: str = "per_molecule", spacing: str = "auto") -> dict:
        """Sample with GeoBFN's own ``forward`` patched with ``sampler`` (``spacing``: the
        option of that name).  Atom counts come from
        the config's ``n_node_histogram``, drawn per molecule from ``(seed, index)``; positions
        are scaled by the dataset's ``pos`` normaliser (2.0 on QM9); charges are decoded to atom
        types by the nearest anchor ``(2 Z - 1) / max(Z) - 1`` as GeoBFN's ``charge_decode``."""
        import stomax

        model = self.loaded(model)
        if not model.n_node_histogram:
            raise AdapterError("geobfn sample_molecules needs the atom-count histogram of the "
                               "model's config (dataset.n_node_histogram)")
        hist = np.asarray(model.n_node_histogram, dtype=np.float64)
        counts = draw_num_atoms(np.arange(len(hist)), hist / hist.sum(), seed,
                                range(first_index, first_index + n_samples))
        atomic_nb = np.asarray(model.atomic_nb[model.remove_h:])
        anchors = torch.tensor([(2 * k - 1) / max(model.atomic_nb) - 1 for k in atomic_nb])
        out = {"positions": np.zeros((n_samples, max(counts, default=0), 3), dtype=np.float32)}
        out["atom_types"] = np.zeros(out["positions"].shape[:2], dtype=np.int64)
        out["charges"] = np.zeros(out["positions"].shape[:2], dtype=np.float32)
        out["node_mask"] = np.zeros(out["positions"].shape[:2], dtype=bool)
        net = model.module
        if rng == "global":
            torch.manual_seed(seed)
        options = {"spacing": spacing} if spacing != "auto" else {}
        with stomax.use(net, sampler, rng=rng, seed=seed, options=options) as active, torch.no_grad():
            for start in range(0, n_samples, batch_size):
                sizes = [int(n) for n in counts[start:start + batch_size]]
                seg = torch.repeat_interleave(torch.arange(len(sizes)), torch.tensor(sizes)).to(net.device)
                active.molecules_seen = first_index + start
                x, h = net(n_nodes=int(seg.numel()), edge_index=_full_edges(sizes).to(net.device),
                           sample_steps=n_steps, segment_ids=seg)[-1]
                kinds = (h[:, :1].cpu() - anchors).abs().argmin(dim=-1).numpy()
                rows = np.arange(start, start + len(sizes))
                _scatter_rows(out, rows, sizes, positions=x.detach().cpu().numpy() * model.pos_normalizer,
                              atom_types=kinds, charges=atomic_nb[kinds])
                if progress is not None:
                    progress(start + len(sizes))
            out["nfe"] = getattr(active, "nfe", None)
        return out


def _scatter_rows(out: dict, rows, sizes, **flat) -> None:
    """Write flat per-atom arrays into the padded (M, N, ...) arrays of ``out`` at ``rows``."""
    at = 0
    for i, n in zip(rows, sizes):
        for k, v in flat.items():
            out[k][i, :n] = v[at:at + n]
        out["node_mask"][i, :n] = True
        at += n


def _cpu_init(native, active):
    def __init__(self, *args, **kwargs):
        args, kwargs = _cpu_device(args, kwargs)
        with compat.cuda_on_cpu():
            return native(self, *args, **kwargs)
    return __init__


def _cpu_device(args: tuple, kwargs: dict) -> tuple[tuple, dict]:
    """``bfn4MolEGNN(in_node_nf, hidden_nf, device="cuda", ...)`` arguments with a CUDA device
    mapped to the CPU where there is no CUDA."""
    if len(args) >= 3:  # positional device is the 3rd parameter
        return (*args[:2], compat.cuda_to_cpu(args[2]), *args[3:]), kwargs
    return args, {**kwargs, "device": compat.cuda_to_cpu(kwargs.get("device", "cuda"))}


def _full_edges(sizes) -> torch.Tensor:
    """Fully connected edges (no self loops) within each molecule of a flat batch."""
    parts, start = [], 0
    for n in sizes:
        i, j = torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij")
        keep = i != j
        parts.append(torch.stack([i[keep], j[keep]]) + start)
        start += n
    return torch.cat(parts, dim=1) if parts else torch.zeros((2, 0), dtype=torch.long)


def read_upstream_config(checkout) -> dict:
    """The checkout's ``configs/bfn4molgen.yaml`` with GeoBFN's custom tags (``!ENV``, ``!SUB``,
    ``!PATHJOIN``) read as plain values (``${name:-default}`` -> default); {} if unreadable."""
    import re

    import yaml

    class _Loader(yaml.SafeLoader):
        pass

    def tag(loader, node):
        if isinstance(node, yaml.ScalarNode):
            v = loader.construct_scalar(node)
            m = re.fullmatch(r"\$\{[^:}]*:-([^}]*)\}", str(v))
            return yaml.safe_load(m.group(1)) if m else v
        return None

    for t in ("!ENV", "!SUB", "!PATHJOIN"):
        _Loader.add_constructor(t, tag)
    try:
        return yaml.load((Path(checkout) / "configs" / "bfn4molgen.yaml").read_text(), Loader=_Loader) or {}
    except (OSError, yaml.YAMLError):
        return {}


ADAPTER = GeoBFNAdapter()
