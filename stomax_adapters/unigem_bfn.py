"""UniGEM's BFN variant (``EnVariationalDiffusion.sample_bfn`` / ``sample_bfn_optimal_sampling``
of ``fengshikun/UniGEM``): the patch points and hooks :class:`stomax_adapters.unigem.UniGEMAdapter`
uses for BFN models.  Both methods are inline loops, each replaced as a whole (same signature,
same ``(theta_traj, segment_ids)``) by :func:`stomax.loop.sample` over the flat state of the real
atoms: coordinates, plus the charge BFN without the atom-type head.  Native: the all-zero prior,
the +-10 input clamp, masking and zero CoM at the top of every step, ``bfn_pred`` at ``max(t,
t_min)``, the head (its final call gives the atom types), the charge decode, the final call.
The BFN mapping and options are in :mod:`stomax.bfn`.

Two loop conventions ("flavours"), one per upstream method (option ``bfn_flavour`` overrides):

``sample_bfn`` (native BFN)
    Coefficients at the grid times, as GeoBFN; ``default`` reproduces it (Markov + posterior,
    the +-10 sender clamp, coordinate noise then charge noise).
``optimal_sampling`` (the authors' StoMax, ``--optimal_sampling 1``)
    Coordinates with float32 schedule values at ``max(t, t_min)``, an unused sender draw before
    each coordinate draw, the new coordinates clamped to +-10 and projected, the charge updated
    by the native rule, ``theta_traj`` holding the new state -- all as upstream.
    ``stomax.sampler("stomax", var="unigem")`` reproduces the unpatched method for the same seed.
"""
from __future__ import annotations

import sys

import numpy as np
import torch

from stomax import loop
from stomax.adapter import PatchPoint
from stomax.errors import PatchError, SamplerValueError
from stomax.noise import FlatNoise, remove_mean
from stomax.samplers import ChannelSplit, Coefficients, make_default

from stomax import bfn

__all__ = ["patch_points", "unigem_bfn_loop", "sample_molecules", "predict", "schedule", "FLAVOURS", "OPTIONS"]

FLAVOURS = ("sample_bfn", "optimal_sampling")
OPTIONS = {**bfn.BFN_OPTIONS,
           "bfn_flavour": "UniGEM BFN loop conventions: sample_bfn (native BFN) or optimal_sampling "
                          "(the authors' --optimal_sampling 1 conventions); default: the method patched"}


def _unflat(rows: torch.Tensor, flat: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """The flat state of the real atoms (``rows``: their indices in the padded ``B * N``) back
    in the padded layout of ``like``, zeros elsewhere."""
    out = torch.zeros_like(like)
    out.view(-1, out.shape[-1]).index_copy_(0, rows, flat)
    return out


def _flat(rows: torch.Tensor, padded: torch.Tensor) -> torch.Tensor:
    """The real atoms of a padded ``(B, N, D)`` tensor, in row order (``padded[mask]``)."""
    return padded.reshape(-1, padded.shape[-1]).index_select(0, rows)


def _charge_x0(model, k_hat):
    k_c = model.K_c.unsqueeze(-1).unsqueeze(0).to(k_hat.device)
    e_k_hat = (k_hat * k_c).sum(dim=1, keepdim=True)
    return model.K_c[(e_k_hat - k_c).abs().argmin(dim=1).to(model.K_c.device)].to(k_hat.device)


def _widths(model) -> tuple[int, ...]:
    """The chain's state: coordinates, plus the charge BFN without the atom-type head."""
    return (3,) if model.atom_type_pred else (3, 1)


def _t_net(model, t, n_samples, device):
    t_net = torch.clamp(torch.ones((n_samples, 1)).to(device) * t, min=model.t_min)
    return t_net, (1 - torch.pow(model.sigma1_coord, 2 * t_net)).unsqueeze(-1), \
        (1 - torch.pow(model.sigma1_charges, 2 * t_net)).unsqueeze(-1)


def _call_net(model, t, mu_pos_t, mu_charge_t, node_mask, edge_mask, context, g_coord, g_charge, rows):
    """``bfn_pred``: (coord_pred flat, atom-type probabilities or None, k_hat or None);
    ``rows``: the real atoms' indices in the padded ``B * N`` (see :func:`_flat`)."""
    out = model.bfn_pred(t, mu_pos_t, mu_charge_t, node_mask, edge_mask, context, g_coord, g_charge)
    if model.atom_type_pred:
        n_samples, n_nodes = mu_pos_t.shape[:2]
        h = _flat(rows, out[1].reshape(n_samples, n_nodes, -1))
        return out[0], torch.softmax(h[:, :model.atom_types], dim=1), None
    return out[0], None, out[1]


def _padded(x_flat, context):
    """The flat chain state as upstream's padded ``(mu_pos_t, mu_charge_t)``."""
    rows, like = context["rows"], context["like"]
    pos = _unflat(rows, x_flat[:, :3], like[..., :3])
    charge = _unflat(rows, x_flat[:, 3:], like[..., 3:]) if x_flat.shape[1] > 3 else context["mu_charge"]
    return pos, charge


def predict(model, x_t, t, context):
    """The ``predict_eps`` hook for UniGEM BFN models: ``x_t`` is the flat state of the real
    atoms (coordinates, plus the charge without the head); returns the x0 prediction (and the
    head's atom-type probabilities as ``aux``).  ``context``: ``node_mask``, ``edge_mask``,
    ``context``, ``rows`` (the real atoms in the padded B * N), ``like`` (the padded layout) and ``mu_charge`` (with the head)."""
    node_mask = context["node_mask"]
    t_net, g_coord, g_charge = _t_net(model, t, node_mask.shape[0], node_mask.device)
    mu_pos, mu_charge = _padded(x_t, context)
    coord_pred, types_pred, k_hat = _call_net(model, t_net, mu_pos, mu_charge, node_mask,
                                              context["edge_mask"], context.get("context"), g_coord, g_charge,
                                              context["rows"])
    x0 = coord_pred if types_pred is not None else torch.cat([coord_pred, _charge_x0(model, k_hat)], dim=1)
    return loop.Prediction(x0=x0, aux=types_pred)


def _joint_schedule(model):
    """``t -> (mu, sigma)`` per channel of the state (float64), with the model's ``sigma1``
    values read once (they may live on the device)."""
    s1c, s1h = bfn.as_float(model.sigma1_coord), bfn.as_float(model.sigma1_charges)
    parts = [(3, lambda u: bfn.bfn_schedule(u, s1c)), (1, lambda u: bfn.bfn_schedule(u, s1h))]
    return bfn.joint_schedule(parts[:len(_widths(model))])


def schedule(model, t):
    """The ``schedule`` hook for UniGEM BFN models: per channel of the state (float64)."""
    return _joint_schedule(model)(bfn.as_float(t))


def _optimal_sampling_chain(model, chain: loop.Chain, flat: FlatNoise, project) -> None:
    """The authors' ``--optimal_sampling 1`` conventions on ``chain``: coordinates with float32
    schedule values at the clamped times ``max(t, t_min)``, the unused sender draw before each
    coordinate draw, the new coordinates clamped to +-10 and projected, the charge (without the
    head) updated by the native rule."""
    s1c, s1h, t_min = model.sigma1_coord.detach().cpu(), bfn.as_float(model.sigma1_charges), float(model.t_min)
    parts = [(3, lambda u: bfn.bfn_schedule_float32(max(u, t_min), s1c)), (1, lambda u: bfn.bfn_schedule(u, s1h))]
    widths = _widths(model)
    chain.schedule = bfn.joint_schedule(parts[:len(widths)])

    def noise(like):
        flat(like[:, :3])  # upstream draws the (unused) sender noise first
        return torch.cat([flat(like[:, :3]), *([flat(like[:, 3:])] if len(widths) > 1 else [])], dim=1)

    chain.noise = noise
    chain.shape_noise = None
    chain.project = lambda x: torch.cat([project(torch.clamp(x[:, :3], min=-bfn.CLAMP, max=bfn.CLAMP)), x[:, 3:]], 1)
    if len(widths) > 1:
        coords_rule, chosen = chain.first_step, chain.sampler
        chain.sampler = ChannelSplit([(3, chosen), (1, make_default())])

        def first(_, c: Coefficients):
            cc = Coefficients(*(v[..., :3] for v in (c.mu_t, c.sigma_t, c.mu_s, c.sigma_s)))
            return ChannelSplit([(3, coords_rule(chosen, cc)), (1, make_default())])
        chain.first_step = first


def unigem_bfn_loop(model, active, n_samples, n_nodes, node_mask, edge_mask, context,
                    sample_steps=1000, *, flavour="sample_bfn"):
    """``sample_bfn`` / ``sample_bfn_optimal_sampling`` through :func:`stomax.loop.sample`."""
    sampler, options = active.sampler, active.options
    flavour = options.get("bfn_flavour", flavour)
    if flavour not in FLAVOURS:
        raise SamplerValueError(f"option bfn_flavour must be one of {FLAVOURS}, got {flavour!r}")
    bfn.refuse_edm_variance(sampler)
    if getattr(model, "bfn_str", False):
        raise PatchError("stomax unigem_bfn: the bfn_str variant (sample_bfn_str) is not supported")
    dev = node_mask.device
    grid = bfn.bfn_grid(options, sample_steps, (bfn.as_float(model.sigma1_coord), bfn.as_float(model.sigma1_charges)),
                        sampler)
    # the layout of the real atoms, from one host copy of the mask (one read per chain)
    real = torch.nonzero(node_mask.reshape(node_mask.shape[0], -1).cpu() > 0.5)
    rows = (real[:, 0] * node_mask.shape[1] + real[:, 1]).to(dev)
    segment_ids = real[:, 0].to(dev)
    widths = _widths(model)
    project = bfn.segment_projection(model, segment_ids, int(node_mask.shape[0]))

    like = torch.zeros((n_samples, n_nodes, sum(widths))).to(dev)
    mu_charge = torch.zeros((n_samples, n_nodes, 1)).to(dev)  # with the head: never updated

    def before_step(x):
        pos, charge = _padded(x, ctx)
        pos = _remove_mean_with_mask(torch.clamp(pos, min=-bfn.CLAMP, max=bfn.CLAMP) * node_mask, node_mask, model)
        parts = [_flat(rows, pos)]
        if len(widths) > 1:
            parts.append(_flat(rows, torch.clamp(charge, min=-bfn.CLAMP, max=bfn.CLAMP) * node_mask))
        return torch.cat(parts, dim=1)

    ctx = {"node_mask": node_mask, "edge_mask": edge_mask, "context": context, "rows": rows,
           "like": like, "mu_charge": mu_charge}
    flat = FlatNoise(active.rng, active.seed, segment_ids, active.molecules_seen)
    clamp = options.get("clamp_sender", sampler.native)
    chain = loop.Chain(model, sampler, noise=bfn.split_noise(flat, widths), context=ctx, before_step=before_step,
                       shape_noise=(bfn.clamp_sender if clamp else bfn.project_noise)(project),
                       first_step=bfn.first_step_rule(options), schedule=_joint_schedule(model))
    if flavour == "optimal_sampling":
        _optimal_sampling_chain(model, chain, flat, project)

    theta_traj = []

    def record(info: loop.StepInfo):
        x0, aux = info.prediction.x0, info.prediction.aux
        if aux is None:
            theta_traj.append((x0[:, :3], x0[:, 3:]))
        else:
            theta_traj.append((info.x if flavour == "optimal_sampling" else x0, aux))

    state = loop.ChainState(check_every=options.get("check_every", loop.CHECK_EVERY))
    x = loop.sample(chain, torch.zeros((int(segment_ids.numel()), sum(widths))).to(dev), grid, callback=record,
                    state=state)
    active.nfe = state.nfe + 1  # the final call below
    mu_pos, charge = _padded(x, ctx)
    mu_pos, charge = (torch.clamp(v, min=-bfn.CLAMP, max=bfn.CLAMP) for v in (mu_pos, charge))
    t_net, g_coord, g_charge = _t_net(model, grid[-2], n_samples, dev)
    if model.atom_type_pred:
        coord_final, types_final, _ = _call_net(model, t_net, mu_pos, charge, node_mask, edge_mask, context,
                                                g_coord, g_charge, rows)
        theta_traj.append((coord_final, types_final))
    else:
        coord_final, _, k_final = _call_net(model, t_net, mu_pos, charge, node_mask, edge_mask, context,
                                            1 - model.sigma1_coord ** 2, 1 - model.sigma1_charges ** 2, rows)
        theta_traj.append((coord_final, _charge_x0(model, k_final)))
    bfn.warn_if_collapsed(x[:, :3], sampler)
    active.molecules_seen += int(node_mask.shape[0])
    return theta_traj, segment_ids


def _remove_mean_with_mask(x, node_mask, model=None):
    """Zero centre of mass over the real atoms: upstream's ``diffusion_utils.remove_mean_with_mask``
    (the same op as native) where the model's module has it, else :func:`stomax.noise.remove_mean`
    (which leaves a molecule with no atoms at zero instead of dividing by zero)."""
    mod = sys.modules.get(type(model).__module__) if model is not None else None
    fn = getattr(getattr(mod, "diffusion_utils", None), "remove_mean_with_mask", None)
    if fn is not None:
        return fn(x, node_mask)
    return remove_mean(x, node_mask)


def patch_points(adapter, target) -> list[PatchPoint]:
    """Patch points for UniGEM's BFN sampling, appended by ``UniGEMAdapter.patch_points``."""
    cls = target if isinstance(target, type) else type(target)
    points = []
    for attr, flavour in (("sample_bfn", "sample_bfn"), ("sample_bfn_optimal_sampling", "optimal_sampling")):
        if not hasattr(cls, attr):
            continue

        def build(native, active, _flavour=flavour):
            def method(self, n_samples, n_nodes, node_mask, edge_mask, context, sample_steps=1000):
                with torch.no_grad(), adapter.shims():
                    return unigem_bfn_loop(self, active(), n_samples, n_nodes, node_mask, edge_mask,
                                           context, sample_steps, flavour=_flavour)
            return method

        points.append(PatchPoint(target, attr, build))
    return points


def sample_molecules(adapter, model, n_samples: int, sampler, *, n_steps=None, seed: int = 0,
                     first_index: int = 0, batch_size: int = 100, progress=None,
                     rng: str = "per_molecule", spacing: str = "auto") -> dict:
    """``UniGEMAdapter.sample_molecules`` for BFN models (``args.bfn_schedule``): calls the
    patched ``sample_bfn`` directly (all molecules of every batch are kept -- UniGEM's own BFN
    eval loop drops the last one of each batch).  Atom types: the head's final prediction
    (``atom_type_pred``) or the charge decoded to the nearest anchor ``(2 Z - 1) / max(Z) - 1``."""
    import stomax

    steps = int(n_steps) if n_steps is not None else 1000
    max_n = int(model.dataset_info["max_n_nodes"])
    atomic_nb = list(model.dataset_info.get("atomic_nb", [1, 6, 7, 8, 9]))
    anchors = torch.tensor([(2 * k - 1) / max(atomic_nb) - 1 for k in atomic_nb])
    if rng == "global":
        torch.manual_seed(seed)
    pos, types, masks = [], [], []
    done = 0
    dev = next(model.module.parameters()).device
    options = {"spacing": spacing} if spacing != "auto" else {}
    with stomax.use(model.module, sampler, rng=rng, seed=seed, options=options) as active:
        active.molecules_seen = first_index
        while done < n_samples:
            bs = min(batch_size, n_samples - done)
            nodes = [int(v) for v in adapter.node_counts(model, bs, rng, seed, first_index + done).tolist()]
            node_mask = torch.zeros(bs, max_n)
            for k, n in enumerate(nodes):
                node_mask[k, :n] = 1
            edge_mask = node_mask.unsqueeze(1) * node_mask.unsqueeze(2)
            edge_mask *= ~torch.eye(max_n, dtype=torch.bool).unsqueeze(0)
            edge_mask = edge_mask.view(bs * max_n * max_n, 1).to(dev)
            node_mask = node_mask.unsqueeze(2)
            traj, seg = model.module.sample_bfn(bs, max_n, node_mask.to(dev), edge_mask, None, sample_steps=steps)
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
            "node_mask": np.concatenate(masks), "nfe": getattr(active, "nfe", None)}
