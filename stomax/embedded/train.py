"""Train the embedded default model on QM9 (EDM parameterisation, eps-prediction, polynomial_2).

    python -m stomax.embedded.train --out /work/runs/embedded            # start or resume
    python -m stomax.embedded.train --out DIR --init stomax/embedded/weights/qm9_small.pt
                                                                          # warm start from
                                                                          # the shipped EMA weights

Resumes from ``DIR/ckpt.pt`` when present (model, EMA, optimiser, RNG and data-order state, step
and cumulative wall time).  Logs ``DIR/loss.csv`` (step, wall seconds, mean loss of the last
``--log-every`` steps, learning rate), saves ``DIR/ckpt.pt`` atomically every ``--ckpt-minutes``
and a weights-only EMA snapshot ``DIR/ema_step{N}.pt`` every ``--snapshot-minutes``.
Stops cleanly (with a checkpoint) on SIGTERM/SIGINT, at ``--max-steps`` or at ``--stop-at``
(UTC ``HH:MM`` or a unix time).

Data: ``stomax.data.qm9.load_split('train')`` (EDM's 100k split).  Batches hold molecules with
the same atom count (bucketed by size, shuffled per epoch), so no padding is computed.
Loss (EDM's l2 training loss): t ~ U{0..T}, z = mu_t [x, h] + sigma_t eps with eps_x in the
zero-CoM subspace, per-molecule squared error divided by N (3 + F), averaged over the batch.
Options: ``--energy-loss W`` (the spring energy of Kaba, Sareen et al. 2025 on the predicted clean
positions, see :func:`spring_energy`), ``--min-snr GAMMA`` (min-SNR-gamma weighting),
``--clip-grad NORM`` (a fixed gradient-norm clip instead of the adaptive one).
"""
from __future__ import annotations

import argparse
import collections
import csv
import datetime as _dt
import json
import math
import os
import platform
import signal
import sys
import time

import numpy as np
import torch

from .layout import ATOM_CHARGES, NORM_CHARGE, NORM_ONEHOT  # EDM normalize_factors [1, 4, 10]
from .model import EGNNDynamics, count_parameters, remove_mean
from .schedule import Schedule
from ..errors import InputValueError

NUM_CLASSES = 5          # H C N O F
CHARGES = np.array(ATOM_CHARGES)


def features(atom_types: torch.Tensor, charges: torch.Tensor) -> torch.Tensor:
    """(B, N) ints -> (B, N, 6): one-hot / 4 and atomic number / 10 (EDM input normalisation)."""
    oh = torch.nn.functional.one_hot(atom_types.long().clamp(min=0), NUM_CLASSES).float()
    return torch.cat([oh / NORM_ONEHOT, charges.float().unsqueeze(-1) / NORM_CHARGE], dim=-1)


def load_buckets():
    """QM9 train split grouped by atom count: {n: (pos (M,n,3) f32 zero-CoM, types, charges)}."""
    from stomax.data.qm9 import load_split
    d = load_split("train")
    pos, types, ch, mask = d["positions"], d["atom_types"], d["charges"], d["node_mask"].astype(bool)
    n_atoms = mask.sum(1)
    buckets = {}
    for n in np.unique(n_atoms):
        idx = np.nonzero(n_atoms == n)[0]
        m = mask[idx]
        # real atoms first in each row (gather in case padding is interleaved)
        order = np.argsort(~m, axis=1, kind="stable")[:, :n]
        p = np.take_along_axis(pos[idx], order[..., None], axis=1).astype(np.float32)
        p = p - p.mean(1, keepdims=True)
        ty = np.take_along_axis(types[idx], order, axis=1).astype(np.int64)
        c = np.take_along_axis(ch[idx], order, axis=1).astype(np.int64)
        assert (c > 0).all() and (CHARGES[ty] == c).all()
        buckets[int(n)] = (torch.from_numpy(p), torch.from_numpy(ty), torch.from_numpy(c))
    return buckets


def epoch_batches(buckets, batch_size, seed, epoch):
    rng = np.random.default_rng([seed, epoch])
    batches = []
    for n in sorted(buckets):
        m = buckets[n][0].shape[0]
        perm = rng.permutation(m)
        for i in range(0, m, batch_size):
            batches.append((n, perm[i:i + batch_size]))
    order = rng.permutation(len(batches))
    return [batches[i] for i in order]


def lr_at(step, args):
    if step < args.warmup:
        return args.lr * (step + 1) / args.warmup
    if step >= args.decay_steps:
        return args.min_lr
    p = (step - args.warmup) / max(1, args.decay_steps - args.warmup)
    return args.min_lr + 0.5 * (args.lr - args.min_lr) * (1 + math.cos(math.pi * p))


def clip_threshold(recent_norms, fixed=None) -> float:
    """Gradient-norm clip: ``fixed`` when given, else adaptive in EDM's spirit (1.5 x mean + 2 x
    std of the recent, already clipped, norms; 1e3 until 10 are known)."""
    if fixed is not None:
        return float(fixed)
    if len(recent_norms) < 10:
        return 1e3
    return float(1.5 * np.mean(recent_norms) + 2 * np.std(recent_norms))


def parse_low_t(spec):
    """``"P,TMAX"`` -> (P, TMAX): draw t from {0..TMAX} with probability P, else from {0..T}."""
    if not spec:
        return None
    try:
        p, tmax = spec.split(",")
        p, tmax = float(p), int(tmax)
    except ValueError:
        raise SystemExit(f"--low-t wants P,TMAX (e.g. 0.6,300), got {spec!r}") from None
    if not (0.0 <= p <= 1.0 and tmax >= 0):
        raise SystemExit(f"--low-t: P must lie in [0, 1] and TMAX >= 0, got {spec!r}")
    return p, tmax


def draw_t(B, T, gen, low_t=None):
    """Training timesteps: uniform on {0..T} (EDM), or the low-t mixture of ``parse_low_t``."""
    t = torch.randint(0, T + 1, (B,), generator=gen)
    if low_t is not None:
        p, tmax = low_t
        pick = torch.rand(B, generator=gen) < p
        t = torch.where(pick, torch.randint(0, min(tmax, T) + 1, (B,), generator=gen), t)
    return t


#: spring constant scale of the ``exp_dist`` energy loss (Kaba, Sareen et al. 2025, EDM setting)
SPRING_K0 = 42.0
ENERGY_MODES = ("replace", "add")


def pair_distances(x: torch.Tensor) -> torch.Tensor:
    """(B, n, 3) -> (B, n, n) distances; the (zero) diagonal carries no gradient."""
    diff = x.unsqueeze(2) - x.unsqueeze(1)
    return (diff * diff).sum(-1).clamp_min(1e-12).sqrt()


def spring_energy(x: torch.Tensor, x_hat: torch.Tensor, k0: float = SPRING_K0) -> torch.Tensor:
    """Spring energy of the predicted positions ``x_hat`` against the true ``x`` (both (B, n, 3),
    one molecule per row, no padding), per molecule:

        E = sum_{i != j} 1/2 k_ij (d_ij - d^_ij)^2,    k_ij = k0 exp(-d_ij) / n

    with d the true and d^ the predicted interatomic distances (every ordered pair, as over a
    complete graph).  Invariant to rotating, reflecting or translating ``x_hat``: only the
    geometry is penalised, and close pairs (bonds) most."""
    n = x.shape[1]
    d, d_hat = pair_distances(x), pair_distances(x_hat)
    off = ~torch.eye(n, dtype=torch.bool, device=x.device)
    return (0.5 * k0 * torch.exp(-d) / n * (d - d_hat) ** 2 * off).sum((1, 2))


def diffusion_loss(model, sched, x, h, gen, low_t=None, energy_weight=0.0, energy_mode="replace",
                   min_snr=None, parts=None):
    """EDM l2 loss on one same-size batch. x (B,n,3) zero-CoM, h (B,n,F).

    ``energy_weight`` > 0 adds the spring energy loss on x0_hat = (z_t - sigma_t eps_hat) / alpha_t
    (:func:`spring_energy`), weighted alpha_t^2 / sigma_t^2 (which puts it on the scale of an
    eps error) x ``energy_weight``; ``energy_mode="replace"`` drops the position eps-MSE for it
    (the reference code's form: features keep their eps-MSE), ``"add"`` keeps both.
    ``min_snr`` = gamma weights each molecule's loss min(SNR_t, gamma) / SNR_t (Hang et al.
    2023, eps-prediction form; SNR = alpha^2 / sigma^2), i.e. low-noise steps weigh less.
    ``parts`` (a dict) receives the batch's plain eps-MSE under ``"eps_mse"``.

    Every random draw comes from the CPU generator ``gen`` (then moves to ``x.device``), so a
    run resumes exactly and draws the same t and noise on any device."""
    B, n, _ = x.shape
    dev = x.device
    nm = torch.ones(B, n, dtype=torch.bool, device=dev)
    t = draw_t(B, sched.T, gen, low_t)
    mu, sigma = sched.at(t)
    mu, sigma = mu.view(B, 1, 1).to(dev), sigma.view(B, 1, 1).to(dev)
    ex = remove_mean(torch.randn(B, n, 3, generator=gen).to(dev), nm)
    eh = torch.randn(B, n, h.shape[-1], generator=gen).to(dev)
    px, ph = model(mu * x + sigma * ex, mu * h + sigma * eh, t.float().to(dev) / sched.T, nm)
    denom = n * (3 + h.shape[-1])
    err_x, err_h = ((px - ex) ** 2).sum((1, 2)), ((ph - eh) ** 2).sum((1, 2))
    err = err_x + err_h
    if parts is not None:
        parts["eps_mse"] = float((err.detach() / denom).mean())
    if not energy_weight and min_snr is None:
        return (err / denom).mean()
    err = err.float() / denom
    snr = torch.from_numpy(sched.alphas2 / (1.0 - sched.alphas2))[t].float().to(dev)   # (B,)
    if energy_weight:
        if energy_mode not in ENERGY_MODES:
            raise InputValueError(f"energy_mode must be one of {ENERGY_MODES}, got {energy_mode!r}")
        # x0_hat = (z_t - sigma eps_hat) / mu = x + (sigma / mu)(eps - eps_hat), without the
        # cancellation of the first form at high noise
        x_hat = x + (sigma / mu) * (ex - px.float())
        e = spring_energy(x, x_hat)
        if energy_mode == "replace":
            err = err_h.float() / denom
        err = err + energy_weight * snr * e
    if min_snr is not None:
        err = err * snr.clamp(max=float(min_snr)) / snr
    return err.mean()


def _atomic_torch_save(obj, path):
    from stomax._io import atomic_path

    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def _parse_stop(s):
    if not s:
        return None
    if ":" in s:
        hh, mm = s.split(":")
        now = _dt.datetime.now(_dt.timezone.utc)
        tgt = now.replace(hour=int(hh), minute=int(mm), second=0, microsecond=0)
        if tgt < now:
            tgt += _dt.timedelta(days=1)
        return tgt.timestamp()
    return float(s)


def pick_device(spec: str) -> torch.device:
    """``auto`` (cuda where it works), ``cpu``, ``cuda`` or ``cuda:N``, with a clear error."""
    from stomax.device import DeviceError, resolve_device

    try:
        return resolve_device(spec)
    except DeviceError as exc:
        raise SystemExit(str(exc)) from None


def build_parser():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="run directory (checkpoints, loss.csv)")
    p.add_argument("--hidden", type=int, default=128)
    p.add_argument("--layers", type=int, default=4)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--min-lr", type=float, default=1e-4)
    p.add_argument("--warmup", type=int, default=500)
    p.add_argument("--decay-steps", type=int, default=16000, help="cosine decay lr -> min-lr by this step")
    p.add_argument("--ema", type=float, default=0.999)
    p.add_argument("--T", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:1 or auto (cuda when available)")
    p.add_argument("--max-steps", type=int, default=10 ** 9)
    p.add_argument("--stop-at", default=None, help="UTC HH:MM or unix time to stop cleanly")
    p.add_argument("--log-every", type=int, default=50)
    p.add_argument("--ckpt-minutes", type=float, default=4.0)
    p.add_argument("--snapshot-minutes", type=float, default=20.0)
    p.add_argument("--init", default=None, help="weights-only state dict to start from (fresh run only)")
    p.add_argument("--low-t", default=None, metavar="P,TMAX",
                   help="draw t from {0..TMAX} with probability P (else uniform on {0..T}): more "
                        "training where the final bond lengths are decided (default: uniform, EDM)")
    p.add_argument("--energy-loss", type=float, default=0.0, metavar="W",
                   help="weight of the spring energy loss on the predicted clean positions "
                        "(Kaba, Sareen et al. 2025; their EGNN setting: 0.05, lr ~1.3e-4); 0 = off")
    p.add_argument("--energy-mode", choices=ENERGY_MODES, default="replace",
                   help="replace: the energy loss takes the place of the position eps-MSE (the "
                        "reference code); add: both are kept")
    p.add_argument("--min-snr", type=float, default=None, metavar="GAMMA",
                   help="min-SNR-gamma loss weighting min(SNR, GAMMA) / SNR (e.g. 5): low-noise "
                        "steps weigh less (default: off, EDM's uniform weight)")
    p.add_argument("--clip-grad", type=float, default=None, metavar="NORM",
                   help="clip the gradient norm at NORM (e.g. 1.0) instead of the adaptive clip "
                        "(1.5 x mean + 2 x std of the last 50 norms)")
    p.add_argument("--bf16", action="store_true",
                   help="bfloat16 autocast for the forward pass (weights, optimiser and EMA stay "
                        "float32); ~1.3x faster on CPUs with AMX / AVX512-BF16")
    return p


def main(argv=None):
    args = build_parser().parse_args(argv)
    torch.set_num_threads(args.threads)
    device = pick_device(args.device)
    os.makedirs(args.out, exist_ok=True)
    ckpt_path = os.path.join(args.out, "ckpt.pt")
    stop_time = _parse_stop(args.stop_at)
    low_t = parse_low_t(args.low_t)
    if args.energy_loss < 0 or not math.isfinite(args.energy_loss):
        raise SystemExit(f"--energy-loss must be a finite weight >= 0, got {args.energy_loss}")
    if args.min_snr is not None and not args.min_snr > 0:
        raise SystemExit(f"--min-snr must be > 0 (e.g. 5), got {args.min_snr}")
    if args.clip_grad is not None and not args.clip_grad > 0:
        raise SystemExit(f"--clip-grad must be > 0 (e.g. 1.0), got {args.clip_grad}")

    sched = Schedule(args.T)
    torch.manual_seed(args.seed)  # the initial weights are part of the recipe
    model = EGNNDynamics(in_node_nf=NUM_CLASSES + 1, hidden=args.hidden, n_layers=args.layers)
    ema = EGNNDynamics(in_node_nf=NUM_CLASSES + 1, hidden=args.hidden, n_layers=args.layers)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr, amsgrad=True, weight_decay=1e-12)
    gen = torch.Generator().manual_seed(args.seed)
    step, wall, epoch, pos_in_epoch = 0, 0.0, 0, 0
    ck = None
    if os.path.exists(ckpt_path):
        ck = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        model.load_state_dict(ck["model"]); ema.load_state_dict(ck["ema"])
        gen.set_state(ck["gen"])
        step, wall, epoch, pos_in_epoch = ck["step"], ck["wall"], ck["epoch"], ck["pos_in_epoch"]
        print(f"resumed from {ckpt_path}: step {step}, wall {wall:.0f}s", flush=True)
    else:
        if args.init:
            sd = torch.load(args.init, map_location="cpu", weights_only=True)
            model.load_state_dict(sd)
            print(f"initialised from {args.init}", flush=True)
        ema.load_state_dict(model.state_dict())
    for p_ in ema.parameters():
        p_.requires_grad_(False)
    model.to(device); ema.to(device)
    if ck is not None:   # after .to(device): Adam's moments follow the parameters' device
        opt.load_state_dict(ck["opt"])
    n_params = count_parameters(model)
    hardware = (f"{platform.processor() or platform.machine()}, {args.threads} CPU thread(s), "
                f"torch {torch.__version__}")
    if device.type == "cuda":
        hardware += f", {torch.cuda.get_device_name(device)}"
    with open(os.path.join(args.out, "config.json"), "w") as f:
        json.dump(dict(model=model.config, n_params=n_params, args=vars(args), hardware=hardware),
                  f, indent=1)
    # one line per invocation: the recipe of a multi-phase run (export ships it with the weights)
    with open(os.path.join(args.out, "phases.jsonl"), "a") as f:
        f.write(json.dumps(dict(start_step=step, start_wall_s=round(wall, 1),
                                utc=_dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%MZ"),
                                argv=sys.argv[1:] if argv is None else list(argv),
                                hardware=hardware)) + "\n")
    print(f"model {model.config} params {n_params}", flush=True)

    buckets = {n: tuple(a.to(device) for a in b) for n, b in load_buckets().items()}
    print("data: %d molecules in %d size buckets" % (sum(b[0].shape[0] for b in buckets.values()), len(buckets)), flush=True)

    loss_csv = os.path.join(args.out, "loss.csv")
    new_csv = not os.path.exists(loss_csv)
    # eps_mse: the plain eps loss, comparable across loss options (older logs lack the column)
    log_mse = new_csv or open(loss_csv).readline().strip().endswith(",eps_mse")
    fcsv = open(loss_csv, "a", newline="")
    w = csv.writer(fcsv)
    if new_csv:
        w.writerow(["step", "wall_s", "loss", "lr", "eps_mse"])

    stop = {"flag": False}

    def _sig(signum, frame):
        stop["flag"] = True
    signal.signal(signal.SIGTERM, _sig)
    signal.signal(signal.SIGINT, _sig)

    def save():
        _atomic_torch_save(dict(model=model.state_dict(), ema=ema.state_dict(), opt=opt.state_dict(),
                                gen=gen.get_state(), step=step, wall=wall, epoch=epoch,
                                pos_in_epoch=pos_in_epoch, config=model.config, args=vars(args)),
                           ckpt_path)
        _atomic_torch_save(ema.state_dict(), os.path.join(args.out, "ema_latest.pt"))
        with open(os.path.join(args.out, "ema_latest.json"), "w") as f:
            json.dump(dict(step=step, wall_s=wall, epoch=epoch), f)

    batches = epoch_batches(buckets, args.batch_size, args.seed, epoch)
    recent = collections.deque(maxlen=args.log_every)
    recent_mse = collections.deque(maxlen=args.log_every)
    gnorms = collections.deque(maxlen=50)
    last_ckpt = last_snap = time.time()
    t_prev = time.time()
    while not stop["flag"] and step < args.max_steps and (stop_time is None or time.time() < stop_time):
        if pos_in_epoch >= len(batches):
            epoch += 1; pos_in_epoch = 0
            batches = epoch_batches(buckets, args.batch_size, args.seed, epoch)
        n, idx = batches[pos_in_epoch]
        pos_in_epoch += 1
        P, Ty, Ch = buckets[n]
        idx_t = torch.from_numpy(idx).to(device)
        x, h = P[idx_t], features(Ty[idx_t], Ch[idx_t])
        for g in opt.param_groups:
            g["lr"] = lr_at(step, args)
        parts = {}
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=args.bf16):
            loss = diffusion_loss(model, sched, x, h, gen, low_t, energy_weight=args.energy_loss,
                                  energy_mode=args.energy_mode, min_snr=args.min_snr, parts=parts)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        max_norm = clip_threshold(gnorms, args.clip_grad)
        gn = float(torch.nn.utils.clip_grad_norm_(model.parameters(), max_norm))
        gnorms.append(min(gn, max_norm))
        if math.isfinite(gn):
            opt.step()
        with torch.no_grad():
            for pe, pm in zip(ema.parameters(), model.parameters()):
                pe.mul_(args.ema).add_(pm, alpha=1 - args.ema)
        step += 1
        now = time.time()
        wall += now - t_prev
        t_prev = now
        recent.append(loss.item())
        recent_mse.append(parts["eps_mse"])
        if step % args.log_every == 0:
            row = [step, f"{wall:.1f}", f"{np.mean(recent):.5f}", f"{lr_at(step, args):.2e}"]
            w.writerow(row + [f"{np.mean(recent_mse):.5f}"] if log_mse else row)
            fcsv.flush()
            print(f"step {step} epoch {epoch} wall {wall:.0f}s loss {np.mean(recent):.4f} gn {gn:.2f}", flush=True)
        if now - last_ckpt > 60 * args.ckpt_minutes:
            save(); last_ckpt = now
        if now - last_snap > 60 * args.snapshot_minutes:
            _atomic_torch_save(ema.state_dict(), os.path.join(args.out, f"ema_step{step}.pt"))
            last_snap = now
    save()
    _atomic_torch_save(ema.state_dict(), os.path.join(args.out, f"ema_step{step}.pt"))
    fcsv.close()
    print(f"stopped at step {step}, wall {wall:.0f}s", flush=True)


if __name__ == "__main__":
    main()
