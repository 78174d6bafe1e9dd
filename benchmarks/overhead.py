"""Cost of one stomax step against the native EDM posterior step on the same tensors.

    python benchmarks/overhead.py [--batch 100] [--atoms 29] [--features 9] [--repeats 2000]

Both compute x_s from (x_t, eps_hat, z) with per-molecule (B, 1, 1) schedule tensors, as EDM's
``sample_p_zs_given_zt`` does; the network call (milliseconds to seconds) is excluded, so this
is the sampler's whole cost.  Prints microseconds per step and the ratio (stomax / native).
"""
from __future__ import annotations

import argparse
import platform
import time

import torch

import stomax
from stomax.loop import StepState, masked_projection
from stomax.plugins import hooks
from stomax.noise import remove_mean
from stomax.samplers import Coefficients


def native_edm_step(z_t, eps, alpha_t, sigma_t, alpha_s, sigma_s, noise, node_mask):
    """EDM's p(z_s | z_t) (Hoogeboom et al. 2022), masked and re-centred like upstream."""
    alpha_ts = alpha_t / alpha_s
    sigma2_ts = sigma_t**2 - alpha_ts**2 * sigma_s**2
    mu = z_t / alpha_ts - (sigma2_ts / alpha_ts / sigma_t) * eps
    sigma = sigma2_ts.sqrt() * sigma_s / sigma_t
    z_s = (mu + sigma * noise) * node_mask
    return torch.cat([remove_mean(z_s[..., :3], node_mask), z_s[..., 3:]], dim=-1)


def best_of(fn, repeats: int, rounds: int = 5) -> float:
    best = float("inf")
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(repeats):
            fn()
        best = min(best, (time.perf_counter() - t0) / repeats)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=100)
    ap.add_argument("--atoms", type=int, default=29)
    ap.add_argument("--features", type=int, default=9, help="3 positions + one-hot + charge")
    ap.add_argument("--repeats", type=int, default=2000)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    B, N, D = a.batch, a.atoms, a.features
    node_mask = (torch.rand(B, N, 1) < 0.6).float()
    node_mask[:, 0] = 1
    x, eps, z = (remove_mean(torch.randn(B, N, D) * node_mask, node_mask, 3) for _ in range(3))
    at, st_ = torch.full((B, 1, 1), 0.6), torch.full((B, 1, 1), 0.8)
    as_, ss = torch.full((B, 1, 1), 0.61), torch.full((B, 1, 1), (1 - 0.61**2) ** 0.5)
    default = stomax.sampler("default")
    coeffs = Coefficients(at, st_, as_, ss)
    state = StepState(x)
    project = masked_projection(node_mask, 3)

    def hooked():  # what loop.step does around the network call: the step hook, mask, zero CoM
        return project(hooks().step(state=state, eps_hat=eps, coeffs=coeffs, noise=z, sampler=default, history=None, denoise=None).x_s)

    ref = native_edm_step(x, eps, at, st_, as_, ss, z, node_mask)
    ours = hooked()
    maxdiff = (ref - ours).abs().max().item()

    t_native = best_of(lambda: native_edm_step(x, eps, at, st_, as_, ss, z, node_mask), a.repeats)
    t_plain = best_of(lambda: default.step(x, eps, at, st_, as_, ss, z), a.repeats)
    t_hooked = best_of(hooked, a.repeats)
    print(f"stomax step overhead — batch {B} x {N} atoms x {D} channels, float32, "
          f"{a.threads} thread(s), {platform.processor() or platform.machine()}, torch {torch.__version__}")
    print(f"  native EDM posterior step (mask + re-centre)      {t_native * 1e6:8.1f} us")
    print(f"  stomax Sampler.step (formula + checks only)       {t_plain * 1e6:8.1f} us")
    print(f"  stomax step hook + mask + re-centre (loop.step)   {t_hooked * 1e6:8.1f} us")
    print(f"  ratio stomax / native                             {t_hooked / t_native:8.2f}x")
    print(f"  max |stomax default - native| on this step        {maxdiff:8.2e}")
    print("  (an EDM network call on this batch costs milliseconds to seconds; see "
          "benchmarks/overhead_edm.py for whole-sample ratios)")


if __name__ == "__main__":
    main()
