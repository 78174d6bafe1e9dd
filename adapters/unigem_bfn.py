"""UniGEM's BFN variant (``fengshikun/UniGEM``, ``EnVariationalDiffusion.sample_bfn`` and
``sample_bfn_optimal_sampling`` in ``equivariant_diffusion/en_diffusion.py``).

Not an adapter of its own: :class:`stomax_adapters.unigem.UniGEMAdapter` appends the points
returned by :func:`patch_points` to its own, so ``stomax.use(model, ...)`` / ``stomax patch
--repo unigem`` cover both variants.

Both methods are inline loops with no per-step method, so each is replaced as a whole, keeping
its signature ``(n_samples, n_nodes, node_mask, edge_mask, context, sample_steps=1000)`` and its
return value ``(theta_traj, segment_ids)``.  Everything except the update rule stays native:
the all-zero prior, the +-10 input clamp, masking and zero-CoM projection at the top of every
step, the network ``bfn_pred`` (at ``max(t, t_min)``), the atom-type head (``atom_type_pred``:
only coordinates are sampled, the types that count come from the final call), the
nearest-bin-centre charge decode (without the head) and the final call.

Mapping: as GeoBFN (see :mod:`stomax_adapters._bfn_common` and :mod:`stomax_adapters.geobfn`):
``x_t`` = the BFN input mean, ``mu_t = 1 - sigma1^(2t)``, ``sigma_t = sqrt(mu_t (1 - mu_t))``,
BFN time 0 -> 1, coordinates ``sigma1 = 0.001``, charges ``sigma1 = 0.15`` (fixed in UniGEM's
``__init__``), x0-form with the network's ``x0_hat``.

Two loop conventions ("flavours"), one per upstream method:

``sample_bfn`` (native BFN)
    Step ``t_{i-1} -> t_i`` with coefficients at the grid times themselves (``t_0 = 0``: the
    prior, ``mu = sigma = 0``), as upstream's Bayesian update.  ``default`` reproduces it
    (Markov + posterior, the +-10 clamp of the coordinate sender sample, RNG order: coordinate
    noise then charge noise).  The sampler applies to coordinates and (without the head) charges.
    The t = 0 traps are handled as in GeoBFN (option ``first_step``, default ``"posterior"``).
``optimal_sampling`` (the authors' StoMax, ``--optimal_sampling 1``)
    Coefficients at the clamped times ``max(t, t_min)`` for both ends of the step (so
    ``sigma_t > 0`` on the first step), two coordinate draws per step of which the first is
    discarded (upstream draws the unused sender noise), the new coordinates clamped to +-10 and
    projected, charges (without the head) updated natively, and ``theta_traj`` holding the new
    state (with the head) -- all as upstream.  ``stomax.sampler("stomax", var="unigem")``
    (``x_next = gamma_next x0_hat + sqrt(2 sigma_t sigma_next) z``) reproduces the unpatched
    ``sample_bfn_optimal_sampling`` for the same seed; any other sampler runs in the same
    conventions.

The patched ``sample_bfn`` uses the ``sample_bfn`` flavour and the patched
``sample_bfn_optimal_sampling`` the ``optimal_sampling`` flavour; option ``bfn_flavour``
overrides both.  Other options: ``first_step``, ``clamp_sender`` (default: only for
``default``), ``grid`` (explicit BFN times 0 ... 1).  ``var="unigem_accurate"`` (UniGEM's
polynomial_2 EDM formula) is refused here: it is not defined for a BFN schedule.

CPU: UniGEM's ``gaussian_basis`` builds ``torch.linspace(..., device="cuda:0")`` on every
network call; without CUDA the patched methods run with that ``linspace`` on the CPU
(:func:`stomax_adapters._bfn_common.cuda_linspace_on_cpu`).
"""
from __future__ import annotations

import torch

from stomax.adapter import PatchPoint
from stomax.errors import PatchError, SamplerValueError

from . import _bfn_common as bfn

__all__ = ["patch_points", "unigem_bfn_loop", "sample_molecules", "FLAVOURS", "OPTIONS"]

FLAVOURS = ("sample_bfn", "optimal_sampling")
OPTIONS = {**bfn.BFN_OPTIONS,
           "bfn_flavour": "UniGEM BFN loop conventions: sample_bfn (native BFN) or optimal_sampling "
                          "(the authors' --optimal_sampling 1 conventions); default: the method patched"}


def _flat(mask_b: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    return x[mask_b]


def _unflat(mask_b: torch.Tensor, flat: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    out = torch.zeros_like(like)
    out[mask_b] = flat
    return out


def _segment_ids(node_mask: torch.Tensor) -> torch.Tensor:
    counts = node_mask.reshape(node_mask.shape[0], -1).sum(dim=1).round().to(torch.long)
    return torch.repeat_interleave(torch.arange(node_mask.shape[0], device=node_mask.device), counts)


def _charge_x0(model, k_hat):
    k_c = model.K_c.unsqueeze(-1).unsqueeze(0).to(k_hat.device)
    e_k_hat = (k_hat * k_c).sum(dim=1, keepdim=True)
    return model.K_c[(e_k_hat - k_c).abs().argmin(dim=1).to(model.K_c.device)].to(k_hat.device)


def _call_net(model, t, mu_pos_t, mu_charge_t, node_mask, edge_mask, context, g_coord, g_charge):
    """``bfn_pred``: (coord_pred flat, atom-type probabilities or None, k_hat or None)."""
    out = model.bfn_pred(t, mu_pos_t, mu_charge_t, node_mask, edge_mask, context, g_coord, g_charge)
    if model.atom_type_pred:
        h_final_org = out[1]
        n_samples, n_nodes = mu_pos_t.shape[:2]
        h = h_final_org.view(n_samples, n_nodes, -1)[node_mask.squeeze(2).to(torch.bool)]
        return out[0], torch.softmax(h[:, :model.atom_types], dim=1), None
    return out[0], None, out[1]


def unigem_bfn_loop(model, active, n_samples, n_nodes, node_mask, edge_mask, context,
                    sample_steps=1000, *, flavour="sample_bfn"):
    sampler = active.sampler
    options = active.options
    flavour = options.get("bfn_flavour", flavour)
    if flavour not in FLAVOURS:
        raise SamplerValueError(f"option bfn_flavour must be one of {FLAVOURS}, got {flavour!r}")
    if getattr(sampler, "var", None) == "unigem_accurate":
        raise SamplerValueError(
            "var='unigem_accurate' is UniGEM's polynomial_2 (EDM schedule) approximation and is not "
            "defined for the BFN schedule; for the authors' BFN optimal sampling use "
            "stomax.sampler('stomax', var='unigem')")
    if getattr(model, "bfn_str", False):
        raise PatchError("stomax unigem_bfn: the bfn_str variant (sample_bfn_str) is not supported")
    dev = node_mask.device
    s1_coord = bfn.as_float(model.sigma1_coord)
    s1_charge = bfn.as_float(model.sigma1_charges)
    if options.get("grid") is not None:
        grid = bfn.check_bfn_grid(options["grid"], (s1_coord, s1_charge))
    else:
        grid = bfn.uniform_grid(sample_steps)
    first_step = bfn.resolve_first_step(options)
    clamp_sender = 10.0 if options.get("clamp_sender", sampler.native) else None
    t_min = float(model.t_min)
    mask_b = node_mask.squeeze(2).to(torch.bool)
    segment_ids = _segment_ids(node_mask)
    n_mol = int(node_mask.shape[0])
    noise = bfn.FlatNoise(sampler, segment_ids, int(segment_ids.numel()), first_index=active.molecules_seen)

    def project(x):
        return model.zero_center_of_mass(x, segment_ids)

    mu_pos_t = torch.zeros((n_samples, n_nodes, 3)).to(dev)
    mu_charge_t = torch.zeros((n_samples, n_nodes, 1)).to(dev)
    theta_traj = []
    t_net = None
    g_coord = g_charge = None
    for i, (t, s) in enumerate(zip(grid[:-1], grid[1:])):
        t_net = torch.clamp(torch.ones((n_samples, 1)).to(dev) * t, min=model.t_min)
        g_coord = (1 - torch.pow(model.sigma1_coord, 2 * t_net)).unsqueeze(-1)
        g_charge = (1 - torch.pow(model.sigma1_charges, 2 * t_net)).unsqueeze(-1)
        mu_charge_t = torch.clamp(mu_charge_t, min=-10, max=10) * node_mask
        mu_pos_t = torch.clamp(mu_pos_t, min=-10, max=10) * node_mask
        mu_pos_t = _remove_mean_with_mask(mu_pos_t, node_mask, model)
        coord_pred, types_pred, k_hat = _call_net(model, t_net, mu_pos_t, mu_charge_t, node_mask,
                                                  edge_mask, context, g_coord, g_charge)
        x_t = _flat(mask_b, mu_pos_t)
        if flavour == "optimal_sampling":  # the authors' conventions: clamped times, float32 schedule
            tc, sc = max(t, t_min), max(s, t_min)
            c = (*bfn.bfn_schedule_float32(tc, model.sigma1_coord),
                 *bfn.bfn_schedule_float32(sc, model.sigma1_coord))
        else:
            tc, sc = t, s
            c = (*bfn.bfn_schedule(tc, s1_coord), *bfn.bfn_schedule(sc, s1_coord))
        step_sampler = bfn.first_step_sampler(sampler, i == 0, *c, first_step)
        if flavour == "optimal_sampling":
            noise(coord_pred)  # upstream draws the (unused) sender noise first
            z = noise(coord_pred)
            x_s = bfn.family_update(step_sampler, x_t, coord_pred, tc, sc, *c, z, project=None)
            x_s = project(torch.clamp(x_s, min=-10, max=10))
        else:
            z = noise(coord_pred)
            x_s = bfn.family_update(step_sampler, x_t, coord_pred, tc, sc, *c, z, project=project,
                                    clamp_sender=clamp_sender)
        mu_pos_t = _unflat(mask_b, x_s, mu_pos_t)
        if types_pred is None:
            charge_x0 = _charge_x0(model, k_hat)
            theta_traj.append((coord_pred, charge_x0))
            h = (*bfn.bfn_schedule(t, s1_charge), *bfn.bfn_schedule(s, s1_charge))
            if flavour == "optimal_sampling":  # the authors keep the native charge update
                from stomax.samplers import make_default
                charge_sampler = make_default(rng=sampler.rng, seed=sampler.seed)
            else:
                charge_sampler = bfn.first_step_sampler(sampler, i == 0, *h, first_step)
            z = noise(charge_x0)
            h_s = bfn.family_update(charge_sampler, _flat(mask_b, mu_charge_t), charge_x0, t, s, *h, z)
            mu_charge_t = _unflat(mask_b, h_s, mu_charge_t)
        else:
            theta_traj.append((x_s if flavour == "optimal_sampling" else coord_pred, types_pred))

    mu_charge_t = torch.clamp(mu_charge_t, min=-10, max=10)
    mu_pos_t = torch.clamp(mu_pos_t, min=-10, max=10)
    if model.atom_type_pred:
        coord_final, types_final, _ = _call_net(model, t_net, mu_pos_t, mu_charge_t, node_mask,
                                                edge_mask, context, g_coord, g_charge)
        theta_traj.append((coord_final, types_final))
    else:
        coord_final, _, k_final = _call_net(model, t_net, mu_pos_t, mu_charge_t, node_mask, edge_mask,
                                            context, 1 - model.sigma1_coord ** 2,
                                            1 - model.sigma1_charges ** 2)
        theta_traj.append((coord_final, _charge_x0(model, k_final)))
    bfn.warn_if_collapsed(_flat(mask_b, mu_pos_t), sampler)
    active.molecules_seen += n_mol
    return theta_traj, segment_ids


def _remove_mean_with_mask(x, node_mask, model=None):
    """Zero centre of mass over the real atoms: upstream's ``diffusion_utils.remove_mean_with_mask``
    (the same op as native) where the model's module has it, else the same formula."""
    import sys

    mod = sys.modules.get(type(model).__module__) if model is not None else None
    fn = getattr(getattr(mod, "diffusion_utils", None), "remove_mean_with_mask", None)
    if fn is not None:
        return fn(x, node_mask)
    n = node_mask.sum(1, keepdims=True)
    mean = torch.sum(x, dim=1, keepdim=True) / n
    return x - mean * node_mask


def patch_points(target) -> list[PatchPoint]:
    """Patch points for UniGEM's BFN sampling, appended by ``UniGEMAdapter.patch_points``."""
    cls = target if isinstance(target, type) else type(target)
    points = []
    for attr, flavour in (("sample_bfn", "sample_bfn"), ("sample_bfn_optimal_sampling", "optimal_sampling")):
        if not hasattr(cls, attr):
            continue

        def build(native, active, _flavour=flavour):
            def method(self, n_samples, n_nodes, node_mask, edge_mask, context, sample_steps=1000):
                with torch.no_grad(), bfn.cuda_linspace_on_cpu():
                    return unigem_bfn_loop(self, active(), n_samples, n_nodes, node_mask, edge_mask,
                                           context, sample_steps, flavour=_flavour)
            method.__wrapped__ = native
            return method

        points.append(PatchPoint(target, attr, build))
    return points


def sample_molecules(adapter, model, n_samples: int, sampler, *, n_steps=None, seed: int = 0,
                     first_index: int = 0, batch_size: int = 100, progress=None) -> dict:
    """``UniGEMAdapter.sample_molecules`` for BFN models (``args.bfn_schedule``): calls the
    patched ``sample_bfn`` directly (all molecules of every batch are kept -- UniGEM's own BFN
    eval loop drops the last one of each batch).  Atom types: the head's final prediction
    (``atom_type_pred``) or the charge decoded to the nearest anchor ``(2 Z - 1) / max(Z) - 1``."""
    import numpy as np

    import stomax

    info = getattr(model, "_stomax_info", None)
    if info is None:
        raise SamplerValueError("load the UniGEM model with the unigem adapter's load_model() first")
    if isinstance(sampler, str):
        sampler = stomax.sampler(sampler)
    dataset_info = info["dataset_info"]
    steps = int(n_steps) if n_steps is not None else 1000
    max_n = int(dataset_info["max_n_nodes"])
    atomic_nb = list(dataset_info.get("atomic_nb", [1, 6, 7, 8, 9]))
    anchors = torch.tensor([(2 * k - 1) / max(atomic_nb) - 1 for k in atomic_nb])
    if sampler.rng == "global":
        torch.manual_seed(seed)
    pos, types, masks = [], [], []
    done = 0
    with stomax.use(model, sampler) as active:
        active.molecules_seen = first_index
        while done < n_samples:
            bs = min(batch_size, n_samples - done)
            nodes = adapter._node_counts(info["nodes_dist"], bs, sampler, seed, first_index + done)
            nodes = [int(v) for v in (nodes.tolist() if hasattr(nodes, "tolist") else nodes)]
            node_mask = torch.zeros(bs, max_n)
            for k, n in enumerate(nodes):
                node_mask[k, :n] = 1
            edge_mask = node_mask.unsqueeze(1) * node_mask.unsqueeze(2)
            edge_mask *= ~torch.eye(max_n, dtype=torch.bool).unsqueeze(0)
            edge_mask = edge_mask.view(bs * max_n * max_n, 1)
            node_mask = node_mask.unsqueeze(2)
            traj, seg = model.sample_bfn(bs, max_n, node_mask, edge_mask, None, sample_steps=steps)
            x, h = traj[-1]
            t = h.argmax(1) if h.shape[-1] > 1 else (h[:, :1].cpu() - anchors).abs().argmin(dim=-1)
            mask_b = node_mask.squeeze(2).bool()
            p = torch.zeros(bs, max_n, 3)
            p[mask_b] = x.detach().cpu().float()
            a = torch.zeros(bs, max_n, dtype=torch.long)
            a[mask_b] = t.cpu().long()
            pos.append(p.numpy())
            types.append(a.numpy())
            masks.append(mask_b.numpy())
            done += bs
            if progress is not None:
                progress(done)
    return {"positions": np.concatenate(pos).astype(np.float32), "atom_types": np.concatenate(types),
            "node_mask": np.concatenate(masks)}
