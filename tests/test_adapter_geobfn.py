"""GeoBFN integration tests against a local checkout (``STOMAX_GEOBFN_REPO``), with tiny
random-weight upstream models.  Skipped, with the reason, when the variable is unset.

Exactness (SPEC 5 "Testing exactness"): (a) per step, from native's own states; (b) full chains
with the random network (10, 50 steps) and with the network tamed (1000 steps: exact Gaussian
x0 plus a small bounded random term; the +-10 sender clamp fires there)."""
from __future__ import annotations

import math

import pytest
import torch

import stomax
from stomax import bfn
from stomax_adapters import geobfn
from stomax.loop import eps_from_x0
from stomax.samplers import Coefficients

pytestmark = pytest.mark.integration

SIZES = (3, 5)


@pytest.fixture(scope="module")
def upstream(request):
    from conftest import upstream_repo

    repo = upstream_repo("geobfn")
    mod = geobfn.import_bfn_base(repo)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny tensors: intra-op threads only contend on a busy CPU
    yield repo, mod
    torch.set_num_threads(threads)
    _forget_checkout(repo)


def _forget_checkout(repo):
    """Drop GeoBFN's modules (its ``core`` is a namespace package) and its sys.path entry, so
    tests importing other checkouts in the same process do not trip over them."""
    import sys

    root = str(repo)
    for name in list(sys.modules):
        if name.split(".", 1)[0] != "core":
            continue
        f = getattr(sys.modules[name], "__file__", None)
        if f is None or str(f).startswith(root):
            del sys.modules[name]
    while root in sys.path:
        sys.path.remove(root)


def _tiny(mod, seed=0, **kw):
    torch.manual_seed(seed)
    args = dict(n_layers=2, sigma1_coord=0.001, sigma1_charges=0.15, bins=9, sample_steps=10,
                charge_discretised_loss=True, charge_clamp=True, t_min=1e-4)
    args.update(kw)
    m = geobfn.build_model(mod.bfn4MolEGNN, 16, 16, **args)
    m.eval()
    return m


def _batch():
    seg = torch.cat([torch.full((n,), k, dtype=torch.long) for k, n in enumerate(SIZES)])
    return int(seg.numel()), geobfn._full_edges(SIZES), seg


def _native(m, steps, seed):
    n, e, seg = _batch()
    torch.manual_seed(seed)
    with torch.no_grad():
        return m(n, e, sample_steps=steps, segment_ids=seg)


def _patched(m, steps, seed, sampler="default", **kw):
    n, e, seg = _batch()
    torch.manual_seed(seed)
    with stomax.use(m, sampler, **kw), torch.no_grad():
        return m(n, e, sample_steps=steps, segment_ids=seg)


def _maxdiff(a, b):
    dx = max(float((p[0] - q[0]).abs().max()) for p, q in zip(a, b))
    dh = max(float((p[1] - q[1]).abs().max()) for p, q in zip(a, b))
    return dx, dh


def _tame(m, seed=1):
    """Exact Gaussian x0 (N(0, 1) coordinates) + 0.01 tanh(random linear): smooth, bounded."""
    g = torch.Generator().manual_seed(seed)
    W = torch.randn(3, 3, generator=g)
    Wc = torch.randn(1, 9, generator=g)

    def net(time, mu_charge_t, mu_pos_t, gamma_coord, gamma_charge, edge_index, edge_attr=None,
            segment_ids=None, inference=False):
        x0 = mu_pos_t / (gamma_coord + 1 - gamma_coord) + 0.01 * torch.tanh(mu_pos_t @ W)
        x0 = m.zero_center_of_mass(x0, segment_ids)
        a = 3 * mu_charge_t @ Wc + time
        p = torch.exp(a - a.max(dim=1, keepdim=True).values)  # softmax (torch.softmax is slow on CPU here)
        p = (p / p.sum(dim=1, keepdim=True)).unsqueeze(-1)  # (N, bins, 1)
        return x0, p

    m.interdependency_modeling = net
    return m


@pytest.mark.parametrize("steps", [10, 50])
def test_default_reproduces_native_random_network(upstream, steps):
    _, mod = upstream
    m = _tiny(mod)
    nat, pat = _native(m, steps, 5), _patched(m, steps, 5)
    dx, dh = _maxdiff(nat, pat)
    scale = float(nat[-1][0].abs().max())
    print(f"\nGeoBFN random net, {steps} steps: max|diff| coords {dx:.3g} (|x| max {scale:.3g}), "
          f"charges {dh:.3g}")
    assert len(nat) == len(pat) == steps + 1
    assert dx < 1e-5 * max(1.0, scale) * steps and dh == 0.0


def test_default_per_step_from_native_states(upstream):
    """One patched step from each native state x_t, with native's own noise, lands on native's
    next state (float32 round-off)."""
    _, mod = upstream
    m = _tiny(mod)
    steps = 10
    n, e, seg = _batch()
    states = []
    net = m.interdependency_modeling

    def rec(**kw):
        out = net(**kw)
        states.append((kw["mu_pos_t"].clone(), kw["mu_charge_t"].clone(), out[0], out[1]))
        return out

    m.interdependency_modeling = rec
    torch.manual_seed(11)
    with torch.no_grad():
        m(n, e, sample_steps=steps, segment_ids=seg)
    del m.interdependency_modeling
    torch.manual_seed(11)
    noises = [(torch.randn(n, 3), torch.randn(n, 1)) for _ in range(steps)]
    grid = bfn.uniform_grid(steps)
    sampler = stomax.sampler("default")
    proj = lambda x: m.zero_center_of_mass(x, seg)  # noqa: E731
    worst = worst_h = 0.0
    for i in range(steps):
        x_t, h_t, x0, k_hat = states[i]
        t, s = grid[i], grid[i + 1]
        # the patched step's own pieces: the adapter's schedule, native's sender clamp, the family step
        c = Coefficients(*geobfn.ADAPTER.schedule(m, t), *geobfn.ADAPTER.schedule(m, s))
        state, x0_all = torch.cat([x_t, h_t], 1), torch.cat([x0, geobfn._charge_x0(m, k_hat)], 1)
        z = bfn.clamp_sender(proj)(torch.cat(noises[i], 1), x0_all, c, sampler)
        eps = eps_from_x0(state, x0_all, c.mu_t, c.sigma_t)
        out = sampler.step(state, eps, c.mu_t, c.sigma_t, c.mu_s, c.sigma_s, z, x0_hat=x0_all, t=t, s=s)
        x_s, h_s = out[:, :3], out[:, 3:]
        x_next, h_next = states[i + 1][0], states[i + 1][1]
        x_s = proj(torch.clamp(x_s, -10, 10))
        rel = float((x_s - x_next).abs().max()) / max(1.0, float(x_next.abs().max()))
        worst = max(worst, rel)
        worst_h = max(worst_h, float((torch.clamp(h_s, -10, 10) - h_next).abs().max()))
    print(f"\nGeoBFN per-step (10 steps, random net): max relative |diff| coords {worst:.3g}, "
          f"charges {worst_h:.3g}")
    assert worst < 5e-6 and worst_h < 1e-5


def test_default_reproduces_native_tamed_1000_steps(upstream):
    _, mod = upstream
    m = _tame(_tiny(mod))
    nat = _native(m, 1000, 2)
    pat = _patched(m, 1000, 2)
    dx, dh = _maxdiff(nat, pat)
    # how often the +-10 sender clamp fires in native (recomputed from the same noise)
    print(f"\nGeoBFN tamed network, 1000 steps: max|diff| coords {dx:.3g} (|x| max "
          f"{float(nat[-1][0].abs().max()):.3g}), charges {dh:.3g}")
    assert dx < 1e-4 and dh == 0.0
    # without reproducing the clamp the default would not reproduce native
    off = _patched(m, 1000, 2, options={"clamp_sender": False})
    d_off, _ = _maxdiff(nat, off)
    print(f"  same, sender clamp off: max|diff| {d_off:.3g}")
    assert d_off > 10 * dx


@pytest.mark.parametrize("name,kw", [("stomax", {}), ("ddim", {}), ("markov", {}),
                                     ("interp", {"p_double_prime": 0.5}), ("stomax", {"var": "unigem"})])
def test_other_samplers_run(upstream, name, kw):
    _, mod = upstream
    m = _tame(_tiny(mod))
    out = _patched(m, 20, 0, name, **kw)
    x = out[-1][0]
    assert torch.isfinite(x).all() and float(x.abs().max()) > 1e-3
    assert len(out) == 21 and out[-1][1].shape == (x.shape[0], 1)


def test_ddim_first_step_trap_on_upstream(upstream):
    _, mod = upstream
    m = _tiny(mod)
    ok = _patched(m, 10, 0, "ddim")
    assert float(ok[-1][0].abs().max()) > 1e-3
    with pytest.warns(stomax.StomaxWarning):
        bad = _patched(m, 10, 0, "ddim", options={"first_step": "family"})
    assert float(bad[-1][0].abs().max()) < 1e-6  # every atom at the origin, with a warning


def test_use_restores_and_cpu_init(upstream):
    _, mod = upstream
    cls = mod.bfn4MolEGNN
    before = {k: cls.__dict__.get(k) for k in ("forward", "__init__")}
    with stomax.use(cls, "stomax"):
        # upstream's default device="cuda" and linspace(device="cuda:0") work on a CPU-only box
        m = cls(16, 16, n_layers=1, sample_steps=3)
        assert m.centers.device.type == ("cuda" if torch.cuda.is_available() else "cpu")
        n, e, seg = _batch()
        out = m(n, e, segment_ids=seg)
        assert len(out) == 4
    assert {k: cls.__dict__.get(k) for k in ("forward", "__init__")} == before


def test_load_model_and_sample_molecules(upstream, tmp_path):
    import numpy as np
    import yaml

    repo, mod = upstream
    m = _tiny(mod)
    exp = tmp_path / "logs" / "exp"
    (exp / "checkpoints").mkdir(parents=True)
    torch.save({"state_dict": {f"dynamics.{k}": v for k, v in m.state_dict().items()}},
               exp / "checkpoints" / "last.ckpt")
    cfg = {"dataset": {"name": "qm9", "atomic_nb": [1, 6, 7, 8, 9], "remove_h": False,
                       "atom_decoder": ["H", "C", "N", "O", "F"], "normalizer_dict": {"pos": 2.0},
                       "n_node_histogram": [0, 0, 0, 1, 2, 1]},
           "dynamics": {"in_node_nf": 16, "hidden_nf": 16, "n_layers": 2, "sigma1_coord": 0.001,
                        "sigma1_charges": 0.15, "bins": 9, "sample_steps": 5, "t_min": 1e-4,
                        "charge_discretised_loss": True, "charge_clamp": True}}
    (exp / "config.yaml").write_text(yaml.safe_dump(cfg))
    a = geobfn.ADAPTER
    model = a.load_model(exp, checkout=repo)
    for k, v in m.state_dict().items():
        assert torch.equal(model.module.state_dict()[k], v)
    out = a.sample_molecules(model, 5, stomax.sampler("stomax"), seed=3, batch_size=2, first_index=10)
    assert out["positions"].shape[0] == 5 and out["positions"].dtype == np.float32
    assert out["atom_types"].dtype == np.int64 and out["node_mask"].dtype == bool
    assert out["atom_types"].max() < 5 and out["node_mask"].sum(1).min() >= 3
    again = a.sample_molecules(model, 5, stomax.sampler("stomax"), seed=3, batch_size=5, first_index=10)
    np.testing.assert_allclose(out["positions"], again["positions"], atol=1e-5)  # batch-independent
    d = a.describe_model(model)
    assert len(d["checkpoint_sha256"]) == 64 and d["dataset"] == "qm9" and d["native_sample_steps"] == 5
    assert math.isclose(d["sigma1_coord"], 0.001, rel_tol=1e-6)
