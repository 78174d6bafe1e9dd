"""EDM adapter (``ehoogeboom/e3_diffusion_for_molecules``, ``EnVariationalDiffusion``).

Hooks: ``predict_eps`` is EDM's network ``phi`` (all channels: positions, one-hot, charges);
``schedule`` is its ``gamma`` table (``sigma^2 = sigmoid(gamma)``, ``alpha^2 = sigmoid(-gamma)``).

What is patched (in memory by :func:`stomax.use`, on disk by ``stomax patch --repo edm``):

* ``sample_p_zs_given_zt`` -- the per-step method ``sample()`` calls for every t > 0 -- runs
  :func:`stomax.loop.step`: the network and schedule through the hooks, the step noise from the
  upstream ``sample_combined_position_feature_noise`` at the point upstream draws it (so the
  global torch RNG is consumed in the upstream order), then masking and zero centre of mass.
  With the adapter option ``n_steps=K`` the upstream loop still visits every ``t = j/T``, and
  the patched step takes a real step only at the K-step lattice grid points
  (``stomax.grid.lattice_grid``), passing the others through: the schedule table and the
  network see the same ``t``, and ``model.T`` is never touched.
* ``sample`` / ``sample_chain`` -- leave upstream's loop in charge (node masks, context, the
  final t = 0 decode ``sample_p_xh_given_z0``) and add only per-molecule noise for
  ``rng="per_molecule"`` and the molecule counter.

``"default"`` (Markov mean + posterior variance) is EDM's native rule in closed form; with the
same seed it reproduces native samples up to float round-off.
"""
from __future__ import annotations

import contextlib
import functools
import os
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stomax import loop
from stomax.adapter import Adapter, LoadedModel, PatchPoint
from stomax.errors import AdapterError, PatchError, SamplerValueError
from stomax.grid import check_spacing, lattice_grid, resolve_spacing, spaced_lattice_grid
from stomax.buckets import buckets, unbucket
from stomax.noise import PerMoleculeNoise, as_mask, draw_num_atoms

from stomax import compat, conditional

N_DIMS = 3
_MISSING = object()


@functools.lru_cache(maxsize=32)
def _lattice(T: int, n_steps: int) -> dict[int, int]:
    """Grid point -> its index in the descending K-step lattice grid."""
    return {p: i for i, p in enumerate(lattice_grid(T, n_steps))}


def batch_time(t, x_t) -> torch.Tensor:
    """Model time ``t`` (float, (B,), (B, 1) or (B, 1, 1)) as the (B, 1) tensor EDM's network takes."""
    if not isinstance(t, torch.Tensor) or t.numel() == 1:
        return torch.full((x_t.size(0), 1), float(t), dtype=x_t.dtype, device=x_t.device)
    return t.reshape(x_t.size(0), 1)


@dataclass
class _Run:
    """One upstream ``sample()`` call in flight: its :class:`stomax.loop.ChainState` (the chain
    of the real steps, validated before the first network call) and the upstream iterations
    seen so far.  Upstream's loop visits ``s = T-1, ..., 0`` (a patch marker), so iteration
    ``k`` is at ``s = T-1-k``: the step never reads ``s`` off the device."""

    state: loop.ChainState
    points: list             # the descending lattice grid of the real steps
    lattice: dict            # grid point -> its index in ``points``
    calls: int = 0


_RUNS = threading.local()  # id(model) -> stack of _Run, for the duration of an upstream sample()


def _current_run(model) -> _Run | None:
    stack = getattr(_RUNS, "by_model", {}).get(id(model))
    return stack[-1] if stack else None


@dataclass
class EDMModel(LoadedModel):
    """An EDM-family model loaded from ``MODEL_DIR/args.pickle`` + weights."""

    args: Any = None
    dataset_info: dict = field(default_factory=dict)
    nodes_dist: Any = None
    prop_dist: Any = None
    sample_fn: Any = None  # the checkout's qm9.sampling.sample (what eval_analyze.py calls)


class EDMAdapter(Adapter):
    name = "edm"
    summary = "EDM (Hoogeboom et al. 2022): EnVariationalDiffusion, per-step sample_p_zs_given_zt"
    module = "equivariant_diffusion.en_diffusion"
    module_file = "equivariant_diffusion/en_diffusion.py"
    patch_class = "EnVariationalDiffusion"
    patch_markers = (
        "class EnVariationalDiffusion",
        "def sample_p_zs_given_zt(self, s, t, zt, node_mask, edge_mask, context, fix_noise=False",
        "def sample_combined_position_feature_noise(self, n_samples, n_nodes, node_mask)",
        "def sample(self, n_samples, n_nodes, node_mask, edge_mask, context, fix_noise=False",
        "for s in reversed(range(0, self.T)):",
    )
    checkout_markers = ("equivariant_diffusion/en_diffusion.py", "egnn/models.py", "qm9/models.py",
                        "qm9/sampling.py", "configs/datasets_config.py", "eval_analyze.py")
    #: where the upstream's own evaluation writes its log: (command-line option, file name);
    #: a patched run appends which sampler produced it (``stomax.autopatch``)
    run_logs = (("--model_path", "eval_log.txt"),)
    options = {
        "n_steps": "number of reverse steps K on the model's 1/T lattice (default T; K dividing T "
                   "gives the exact strided grid)",
        "check_every": "steps between two reads of the chain's finiteness flag (default 50; the last step "
                       "is always checked): a diverged chain stops within that many steps",
        "spacing": "how the n_steps lattice points are spread: uniform, logsnr (uniform in log(alpha/sigma)) "
                   "or karras (rho = 7); distinct lattice points, T and 0 kept; default auto: the sampler's "
                   "own (uniform for the family, logsnr for the few-step solvers)",
        "bucket": "sample() runs the molecules of each atom count at their own size instead of padded "
                  "to the largest: true, false, or auto (default: true with rng='per_molecule', where "
                  "it changes nothing but round-off; false with rng='global', whose stream it would change)",
    }
    #: a method only the UniGEM fork has (same module and class name as EDM); False: not the fork
    fork_marker = "sample_bfn"
    is_fork = False
    #: options only UniGEM's main_qm9.py writes into args.pickle (tells its models from EDM's)
    fork_args = ("property_pred", "atom_type_pred", "sep_noisy_node", "branch_layers_num", "prediction_threshold_t")

    def check_options(self, options: dict) -> dict:
        options = super().check_options(options)
        n = options.get("n_steps")
        if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
            raise SamplerValueError(f"option n_steps must be a whole number of steps >= 1, got {n!r}")
        check_spacing(options.get("spacing"))
        if "check_every" in options:
            loop.ChainState(check_every=options["check_every"])  # refuses a bad value in one line
        if options.get("bucket", "auto") not in (True, False, "auto"):
            raise SamplerValueError(f"option bucket must be true, false or auto, got {options['bucket']!r}")
        return options

    # ------------------------------------------------------------------ recognising
    def claims(self, target) -> bool:
        cls = target if isinstance(target, type) else type(target)
        return super().claims(target) and hasattr(cls, self.fork_marker) == self.is_fork

    def default_target(self):
        for modname, mod in list(sys.modules.items()):
            if mod is None or not (modname == self.module or modname.endswith("." + self.module)):
                continue
            cls = getattr(mod, self.patch_class, None)
            if isinstance(cls, type) and self.claims(cls):
                return cls
        raise PatchError(f"adapter {self.name!r}: no {self.patch_class} of {self.name} is imported "
                         f"({self.module}); import it first or pass the class or a model instance")

    def verify_checkout(self, path: Path) -> Path:
        root = super().verify_checkout(path)
        src = (root / self.module_file).read_text(encoding="utf-8", errors="replace")
        if not self.is_fork and f"def {self.fork_marker}(" in src:
            raise PatchError(f"{root} is a UniGEM checkout (its {self.patch_class} has "
                             f"{self.fork_marker}); use --repo unigem")
        return root

    # ------------------------------------------------------------------------ hooks
    def predict_eps(self, model, x_t, t, context):
        """``phi`` on ``x_t`` (B, N, D); ``context``: ``node_mask``, ``edge_mask``, ``context``."""
        return model.phi(x_t, batch_time(t, x_t), context.get("node_mask"), context.get("edge_mask"),
                         context.get("context"))

    def schedule(self, model, t):
        """``(alpha_t, sigma_t)`` at model time ``t`` (float or tensor), shaped to broadcast
        against (B, N, D) samples."""
        if not isinstance(t, torch.Tensor):
            t = torch.full((1, 1, 1), float(t))
        elif t.dim() < 3:
            t = t.reshape(-1, 1, 1)
        g = model.gamma(t)
        return torch.sqrt(torch.sigmoid(-g)), torch.sqrt(torch.sigmoid(g))

    # -------------------------------------------------------------------- the step
    def coords_only(self, model) -> bool:
        """True when only the coordinates are diffused (UniGEM's atom-type head; EDM: never)."""
        return False

    def diffused(self, model, zt) -> tuple[torch.Tensor, dict]:
        """The part of ``zt`` the chain diffuses, and what else the network needs (EDM: all of it)."""
        return zt, {}

    def joined(self, model, x_s, prediction) -> torch.Tensor:
        """``z_s`` as upstream's loop expects it, from the diffused part (EDM: itself)."""
        return x_s

    def _grid_step(self, model, active, s, t, run: _Run | None = None):
        """``(s, t)`` of the real step taken at this upstream iteration, or None to pass it
        through.  Option ``n_steps``: the iteration whose ``s`` is a point of the K-step lattice
        grid steps there from the grid point above it, so the last iteration (s = 0) is a real
        step, as upstream's own last one.  Inside an upstream ``sample()`` the iteration is
        counted (``run``); a step called on its own reads its ``s``."""
        n_steps = active.options.get("n_steps")
        T = int(model.T)
        if run is not None:
            j = T - 1 - run.calls
            run.calls += 1
            grid = run.lattice
            if len(grid) == T + 1:
                return s, t
        else:
            if n_steps is None or int(n_steps) == T:
                return s, t
            grid = _lattice(T, int(n_steps))
            j = int(round(float(s.reshape(-1)[0]) * T))
        k = grid.get(j)
        if k is None or k == 0:
            return None
        above = run.points[k - 1] if run is not None else list(grid)[k - 1]
        return s, torch.full_like(t, above) / T

    def check_step_arguments(self, model, kwargs) -> None:
        if kwargs:
            raise PatchError(f"stomax {self.name}: unexpected arguments to sample_p_zs_given_zt: "
                             f"{sorted(kwargs)} (the upstream code changed)")

    def _build_step(self, native, active):
        adapter = self

        def sample_p_zs_given_zt(self, s, t, zt, node_mask, edge_mask, context, fix_noise=False, **kwargs):
            """One reverse step ``zt -> zs``: :func:`stomax.loop.step` with upstream's noise function."""
            adapter.check_step_arguments(self, kwargs)
            ap = active()
            run = _current_run(self)
            times = adapter._grid_step(self, ap, s, t, run)
            if times is None:
                return zt
            s, t = times
            x, extra = adapter.diffused(self, zt)
            chain = loop.Chain(
                self, ap.sampler,
                noise=lambda like: self.sample_combined_position_feature_noise(
                    1 if fix_noise else zt.size(0), zt.size(1), node_mask),
                context={"node_mask": node_mask, "edge_mask": edge_mask, "context": context, **extra},
                project=loop.masked_projection(node_mask, N_DIMS))
            x_s, pred, _ = loop.step(chain, x, self.inflate_batch_array(t, zt), self.inflate_batch_array(s, zt),
                                     state=None if run is None else run.state)
            return adapter.joined(self, x_s, pred)

        return sample_p_zs_given_zt

    def _per_molecule_noise(self, model, source: PerMoleculeNoise):
        in_nf = int(model.in_node_nf)
        width = N_DIMS if self.coords_only(model) else N_DIMS + in_nf

        def sample_combined_position_feature_noise(n_samples, n_nodes, node_mask):
            if n_samples != len(source.generators):
                raise SamplerValueError("rng='per_molecule' cannot be combined with fix_noise=True "
                                        "(one noise draw broadcast over the batch); use rng='global'")
            dtype = node_mask.dtype if node_mask.is_floating_point() else torch.get_default_dtype()
            like = torch.empty((n_samples, n_nodes, width), dtype=dtype, device=node_mask.device)
            z = source(like, node_mask, N_DIMS)
            m = as_mask(node_mask, z)
            return z * m if m is not None else z

        return sample_combined_position_feature_noise

    def _begin_run(self, model, ap) -> _Run:
        """The chain of one upstream ``sample()`` call: its grid (T, or the ``n_steps`` lattice
        grid) validated once, before the first network call (one host read)."""
        T = int(model.T)
        n_steps = ap.options.get("n_steps")
        spacing = resolve_spacing(ap.options.get("spacing"), ap.sampler)
        if spacing == "uniform":
            points = lattice_grid(T, None if n_steps is None else int(n_steps))
            host = self.host_schedule(model, [p / T for p in points])
        else:  # the whole lattice, copied once: its lambda places the points
            table = self.host_schedule(model, [k / T for k in range(T + 1)])
            lam = [float(np.log(mu) - np.log(sigma)) for mu, sigma in table]
            points = spaced_lattice_grid(T, None if n_steps is None else int(n_steps), spacing, lam)
            host = [table[p] for p in points]
        grid = [p / T for p in points]
        state = loop.ChainState(grid, check_every=ap.options.get("check_every", loop.CHECK_EVERY))
        chain = loop.Chain(model, ap.sampler, noise=None)
        state.host = host
        state.validated = loop.validate(chain, grid, state.host)
        return _Run(state, points, {p: i for i, p in enumerate(points)})

    def host_schedule(self, model, times) -> list[tuple[float, float]]:
        """``(alpha_t, sigma_t)`` at each model time on the host, from one copy of the gamma table
        (EDM's ``PredefinedNoiseSchedule``, evaluated as the device does: float32 sigmoid, sqrt);
        a learned schedule is evaluated through the ``schedule`` hook and copied once."""
        table = getattr(getattr(model, "gamma", None), "gamma", None)
        if not isinstance(table, torch.Tensor) or table.dim() != 1:
            chain = loop.Chain(model, None, noise=None)
            return loop.to_host([chain.coefficients_at(t) for t in times])
        g = table.detach().cpu()
        T = int(getattr(model.gamma, "timesteps", model.T))
        out = []
        for t in times:
            gt = g[int(round(float(t) * T))]
            out.append((float(torch.sqrt(torch.sigmoid(-gt))), float(torch.sqrt(torch.sigmoid(gt)))))
        return out

    @contextlib.contextmanager
    def _running(self, model, ap):
        """The block of one upstream ``sample()`` call: its :class:`_Run` is current (this thread)."""
        stacks = _RUNS.__dict__.setdefault("by_model", {})
        stack = stacks.setdefault(id(model), [])
        run = self._begin_run(model, ap)
        stack.append(run)
        try:
            yield run
        finally:
            stack.pop()
            if not stack:
                del stacks[id(model)]
        ap.nfe = run.state.nfe + self.final_calls  # the chain's calls and upstream's t = 0 decode
        if len(run.lattice) != int(model.T) + 1 and run.calls != int(model.T):
            raise AdapterError(f"stomax {self.name}: upstream sample() took {run.calls} steps, not the "
                               f"T={int(model.T)} its loop had when the patch was checked; the n_steps "
                               "grid cannot be placed (the upstream code changed)")

    def _sample_block(self, native, model, ap, indices, n_samples, n_nodes, node_mask, args, kwargs):
        """Upstream's own ``sample`` on one block of molecules (global indices ``indices``) as
        one validated chain, with per-molecule noise for ``rng="per_molecule"``."""
        with self._running(model, ap):
            return self._sample_native(native, model, ap, indices, n_samples, n_nodes, node_mask, args, kwargs)

    def _sample_native(self, native, model, ap, indices, n_samples, n_nodes, node_mask, args, kwargs):
        if ap.rng != "per_molecule":
            return native(model, n_samples, n_nodes, node_mask, *args, **kwargs)
        name = "sample_combined_position_feature_noise"
        before = vars(model).get(name, _MISSING)
        setattr(model, name, self._per_molecule_noise(model, PerMoleculeNoise(ap.seed, indices)))
        try:
            return native(model, n_samples, n_nodes, node_mask, *args, **kwargs)
        finally:  # the instance as it was: its own attribute back, or none
            if before is _MISSING:
                delattr(model, name)
            else:
                setattr(model, name, before)

    def _build_sample(self, native, active, bucketing: bool = True):
        adapter = self

        def sample(self, n_samples, n_nodes, node_mask, *args, **kwargs):
            ap = active()
            first, n_samples = ap.molecules_seen, int(n_samples)
            plan = buckets(node_mask, bucketing and _bucket_option(ap, args, kwargs))
            if plan is None:
                out = adapter._sample_block(native, self, ap, range(first, first + n_samples), n_samples,
                                            n_nodes, node_mask, args, kwargs)
            else:
                parts = []
                for rows, size in plan:
                    sub_args, sub_kwargs = _sub_batch(args, kwargs, rows, size, int(n_nodes))
                    parts.append(adapter._sample_block(
                        native, self, ap, [first + r for r in rows.tolist()], len(rows), size,
                        node_mask[rows, :size], sub_args, sub_kwargs))
                out = unbucket(parts, plan, n_samples, int(n_nodes))
            ap.molecules_seen += n_samples
            if os.environ.get("STOMAX_VERBOSE"):
                n_steps = ap.options.get("n_steps")
                grid = f" on a {n_steps}-step lattice grid" if n_steps and int(n_steps) != int(self.T) else ""
                print(f"stomax: {adapter.name} sampled {int(n_samples)} molecules, {n_steps or int(self.T)} "
                      f"steps with {ap.sampler.label()}{grid}", file=sys.stderr)
            return out

        return sample

    def patch_points(self, target) -> list[PatchPoint]:
        cls = target if isinstance(target, type) else type(target)
        for attr in ("sample_p_zs_given_zt", "sample", "phi", "sample_combined_position_feature_noise"):
            if not hasattr(cls, attr) and not hasattr(target, attr):
                raise PatchError(f"{cls.__name__} has no {attr!r}: the upstream {self.name} code changed "
                                 "and this adapter cannot patch it")
        points = [PatchPoint(target, "sample_p_zs_given_zt", self._build_step),
                  PatchPoint(target, "sample", self._build_sample)]
        if hasattr(cls, "sample_chain"):
            points.append(PatchPoint(target, "sample_chain",  # frames of one padded chain: never bucketed
                                     lambda native, active: self._build_sample(native, active, bucketing=False)))
        return points

    # ------------------------------------------------------------------- benchmarking
    def fix_args(self, args) -> None:
        """What the upstream ``eval_analyze.py`` fills in for older ``args.pickle`` files."""
        for key, value in (("normalization_factor", 1), ("aggregation_method", "sum")):
            if not hasattr(args, key):
                setattr(args, key, value)

    def load_model(self, model_path=None, checkout=None, device: str = "cpu") -> EDMModel:
        """Build the model with the checkout's own ``qm9.models.get_model`` from
        ``MODEL_PATH/args.pickle`` and load ``generative_model_ema.npy`` (or
        ``generative_model.npy`` when ``args.ema_decay == 0``), as ``eval_analyze.py`` does.
        ``model_path`` may also name one checkpoint file in that directory (UniGEM's
        ``--checkpoint_epoch``: ``generative_model_ema_2000.npy``)."""
        import pickle

        if model_path is None:
            raise AdapterError(f"adapter {self.name!r} needs the upstream model directory "
                               "(args.pickle + generative_model_ema.npy)")
        checkout = checkout or os.environ.get(f"STOMAX_{self.name.upper()}_REPO")
        if checkout is None:
            raise AdapterError(f"adapter {self.name!r} needs the upstream checkout: pass --checkout DIR "
                               f"(Python: checkout=) or set STOMAX_{self.name.upper()}_REPO")
        root = self.verify_checkout(Path(checkout))
        model_path = Path(model_path).expanduser()
        weights = None
        if model_path.is_file():  # a specific checkpoint, e.g. UniGEM's generative_model_ema_2000.npy
            weights, model_path = model_path, model_path.parent
        if not (model_path / "args.pickle").is_file():
            raise AdapterError(f"{model_path} is not an {self.name} model directory (no args.pickle)")
        with open(model_path / "args.pickle", "rb") as fh:
            args = pickle.load(fh)
        if any(hasattr(args, k) for k in self.fork_args) != self.is_fork:
            other, what = ("unigem", "a UniGEM") if not self.is_fork else ("edm", "an EDM")
            raise AdapterError(f"{model_path} holds {what} model (its args.pickle "
                               f"{'has' if not self.is_fork else 'lacks'} UniGEM's options such as "
                               f"atom_type_pred): use --model {other}:{model_path} with a {other} checkout")
        self.fix_args(args)
        args.cuda = str(device).startswith("cuda")
        args.device = torch.device(device)
        with self.shims():
            qm9_models, qm9_sampling, datasets_config = compat.import_checkout(
                root, ["qm9.models", "qm9.sampling", "configs.datasets_config"])
            dataset_info = datasets_config.get_dataset_info(args.dataset, args.remove_h)
            # a conditional model's property distribution and normaliser, as eval_conditional_qm9.py builds them
            cond = conditional.conditioning(args)
            loaders = conditional.dataloaders(root, args) if cond else None
            module, nodes_dist, prop_dist = qm9_models.get_model(args, args.device, dataset_info,
                                                                 loaders["train"] if cond else None)
            if cond:
                prop_dist.set_normalizer(conditional.property_norms(root, loaders, cond, args.dataset))
        fn = weights.name if weights is not None else (
            "generative_model_ema.npy" if getattr(args, "ema_decay", 0) > 0 else "generative_model.npy")
        module.load_state_dict(torch.load(model_path / fn, map_location=args.device))
        compat.place(module, args.device)
        module.eval()
        from stomax._io import sha256_file

        evaluated = "geom" if "geom" in str(args.dataset) else "qm9"  # qm9_second_half: QM9's molecules
        describe = {
            "adapter": self.name, "checkpoint": str(model_path / fn),
            "checkpoint_sha256": sha256_file(model_path / fn), "upstream_commit": compat.git_commit(root),
            "dataset": evaluated, "timesteps": int(getattr(module, "T", 0)) or None,
            "noise_schedule": getattr(args, "diffusion_noise_schedule", None),
            "include_charges": bool(getattr(args, "include_charges", False)),
            **({"upstream_dataset": args.dataset} if args.dataset != evaluated else {}),
            **({"conditioning": cond} if cond else {})}
        return EDMModel(self, module, dataset=evaluated,
                        describe=describe, args=args, dataset_info=dataset_info, nodes_dist=nodes_dist,
                        prop_dist=prop_dist, sample_fn=qm9_sampling.sample)

    def node_counts(self, model: EDMModel, n: int, rng: str, seed: int, first: int) -> torch.Tensor:
        """Atom counts of molecules ``first .. first + n - 1``: per molecule from ``(seed, index)``,
        or (``rng="global"``) upstream's own ``nodes_dist.sample`` on the global RNG."""
        if rng == "per_molecule":
            d = model.nodes_dist
            return torch.from_numpy(draw_num_atoms(d.n_nodes.cpu().numpy(), d.prob.cpu().double().numpy(),
                                                   seed, range(first, first + n)))
        return model.nodes_dist.sample(n)

    def sample_molecules(self, model, n_samples: int, sampler, *, n_steps: int | None = None,
                         seed: int = 0, first_index: int = 0, batch_size: int = 100,
                         progress=None, rng: str = "per_molecule", bucket="auto", spacing: str = "auto") -> dict:
        """See :meth:`Adapter.sample_molecules`; ``bucket`` is the adapter option (each atom
        count at its own size; ``auto``: with per-molecule noise); ``spacing`` the option of that
        name (how ``n_steps`` lattice points are spread).  ``nfe`` in the result: network calls
        of one chain, the t = 0 decode included."""
        import stomax

        model = self.loaded(model)
        args = model.args
        if rng == "global":
            torch.manual_seed(seed)
        pos, types, masks, charges = [], [], [], []
        targets = {conditional.target_key(p): [] for p in conditional.conditioning(args)}
        options = {"bucket": bucket, **({"n_steps": n_steps} if n_steps is not None else {}),
                   **({"spacing": spacing} if spacing != "auto" else {})}
        done = 0
        with stomax.use(model.module, sampler, rng=rng, seed=seed, options=options) as active:
            active.molecules_seen = first_index
            while done < n_samples:
                bs = min(batch_size, n_samples - done)
                nodes = self.node_counts(model, bs, rng, seed, first_index + done)
                context = self.targets(model, nodes, rng, seed, first_index + done, targets)
                out = model.sample_fn(args, args.device, model.module, model.dataset_info,
                                      prop_dist=model.prop_dist, nodesxsample=nodes, context=context)
                one_hot, charge, x, node_mask = out[:4]
                if isinstance(x, list):  # UniGEM with bond prediction
                    x = x[0]
                pos.append(x.detach().cpu().float().numpy())
                types.append(torch.argmax(one_hot, dim=2).cpu().numpy().astype(np.int64))
                masks.append(node_mask.squeeze(-1).cpu().numpy() > 0.5)
                if getattr(args, "include_charges", False) and charge.numel():
                    charges.append(charge.squeeze(-1).cpu().numpy().astype(np.int64))
                done += bs
                if progress is not None:
                    progress(done)
            nfe = getattr(active, "nfe", None)
        result = {"positions": np.concatenate(pos).astype(np.float32),
                  "atom_types": np.concatenate(types), "node_mask": np.concatenate(masks), "nfe": nfe}
        if charges:
            result["charges"] = np.concatenate(charges)
        result.update({k: np.concatenate(v) for k, v in targets.items()})
        return result

    def targets(self, model: EDMModel, nodes, rng: str, seed: int, first: int, into: dict):
        """The context of molecules ``first ..`` (atom counts ``nodes``) of a conditional model,
        their targets (property units) appended to ``into[target_<property>]``; None when the
        model is unconditional.  Per molecule from ``(seed, index)``
        (:func:`stomax.conditional.draw_targets`), or (``rng="global"``) upstream's own
        ``prop_dist.sample_batch`` on the global RNG, where upstream's ``sample`` draws it."""
        if not into:
            return None
        d = model.prop_dist
        if rng == "per_molecule":
            context, values = conditional.draw_targets(d, nodes, seed, range(first, first + len(nodes)))
        else:
            context = d.sample_batch(nodes)
            values = {p: (context[:, j].double() * float(d.normalizer[p]["mad"])
                          + float(d.normalizer[p]["mean"])).numpy() for j, p in enumerate(d.properties)}
        for p, v in values.items():
            into[conditional.target_key(p)].append(np.asarray(v, dtype=np.float64))
        return context.to(model.args.device)


# ------------------------------------------------------------------------------ buckets

def _bucket_option(ap, args, kwargs) -> bool:
    fix_noise = kwargs.get("fix_noise", args[2] if len(args) > 2 else False)
    choice = ap.options.get("bucket", "auto")
    if fix_noise:  # one noise draw broadcast over the batch: keep the batch whole
        return False
    return ap.rng == "per_molecule" if choice == "auto" else bool(choice)


def _sub_batch(args, kwargs, rows, n, N):
    """The other ``sample`` arguments for a bucket: ``edge_mask`` (B N N, 1) and ``context``
    (B, N, c) cut to the bucket's rows and size."""
    def cut(i, v):
        if i == 0 and isinstance(v, torch.Tensor):  # edge_mask
            return v.reshape(-1, N, N, *v.shape[1:])[rows][:, :n, :n].reshape(-1, *v.shape[1:])
        if i == 1 and isinstance(v, torch.Tensor) and v.dim() >= 2 and v.shape[1] == N:  # context
            return v[rows, :n]
        return v
    names = ("edge_mask", "context")
    args = tuple(cut(i, v) for i, v in enumerate(args))
    kwargs = {k: cut(names.index(k), v) if k in names else v for k, v in kwargs.items()}
    return args, kwargs


ADAPTER = EDMAdapter()
