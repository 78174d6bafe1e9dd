"""The embedded default model: weights, equivariance, sampling, seeding (fast, offline)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from stomax.embedded.loader import EmbeddedModel, load_embedded, weights_path
from stomax.embedded.model import EGNNDynamics
from stomax.embedded.sample import draw_num_atoms, make_grid, sample
from stomax.embedded.schedule import Schedule, polynomial_alphas2


def _small_model(seed=0):
    torch.manual_seed(seed)
    return EmbeddedModel(EGNNDynamics(in_node_nf=6, hidden=32, n_layers=2)).eval()


def _random_rotation(gen):
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=gen, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r))
    if torch.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


# ------------------------------------------------------------------------------ schedule

def test_polynomial_2_schedule_matches_paper_formula():
    s = Schedule(1000)
    a2 = polynomial_alphas2(1000)
    assert a2.shape == (1001,)
    assert np.all(np.diff(a2) < 0)  # signal decreases monotonically
    assert abs(a2[0] - (1 - 1e-5)) < 1e-12 and abs(a2[-1] - 1e-5) < 1e-8
    # alpha^2 = (1-2s) f(t) + s with f = (1-(t/T)^2)^2 away from the clipped end
    x = np.arange(1001) / 1000
    f = (1 - x ** 2) ** 2
    assert np.allclose(a2[:900], (1 - 2e-5) * f[:900] + 1e-5, rtol=0, atol=1e-12)
    ratio = a2[1:] / a2[:-1]
    assert ratio.min() >= 1e-3 * (1 - 1e-9)  # per-step ratio clipped
    assert np.allclose(s.mu ** 2 + s.sigma ** 2, 1.0)
    mu, sigma = s(0.5)
    assert math.isclose(float(mu), s.mu[500], rel_tol=1e-6)
    with pytest.raises(ValueError):
        s(0.5004)  # off the 1/T lattice: refused, never silently rounded


# -------------------------------------------------------------------------- checkpoint

def test_packaged_checkpoint_loads_weights_only():
    with weights_path().open("rb") as f:
        sd = torch.load(f, map_location="cpu", weights_only=True)
    assert all(isinstance(v, torch.Tensor) for v in sd.values())
    model = load_embedded()
    assert isinstance(model, EmbeddedModel)
    n = sum(p.numel() for p in model.parameters())
    assert 100_000 < n < 1_600_000
    assert model.info.get("n_params") == n
    assert len(model.info["checkpoint_sha256"]) == 64


# ------------------------------------------------------------------------- equivariance

def test_predict_eps_shape_and_e3_equivariance():
    model = _small_model()
    gen = torch.Generator().manual_seed(1)
    B, N = 3, 11
    mask = torch.ones(B, N, dtype=torch.bool)
    mask[1, 8:] = False
    x = torch.randn(B, N, 3, generator=gen, dtype=torch.float64) * mask[..., None]
    x = x - x.sum(1, keepdim=True) / mask.sum(1)[:, None, None]
    x = x * mask[..., None]
    h = torch.randn(B, N, 6, generator=gen, dtype=torch.float64) * mask[..., None]
    z = torch.cat([x, h], -1)
    model = model.double()
    t = torch.tensor([0.3, 0.7, 0.01], dtype=torch.float64)
    eps = model.predict_eps(z, t, mask)
    assert eps.shape == (B, N, 9)
    assert torch.all(eps[~mask] == 0)
    # coordinate output is zero centre of mass
    assert torch.allclose(eps[..., :3].sum(1), torch.zeros(B, 3, dtype=torch.float64), atol=1e-10)
    R = _random_rotation(gen)
    shift = torch.randn(1, 1, 3, generator=gen, dtype=torch.float64)
    z2 = torch.cat([(x @ R.T + shift) * mask[..., None], h], -1)
    eps2 = model.predict_eps(z2, t, mask)
    assert torch.allclose(eps2[..., :3], (eps[..., :3] @ R.T) * mask[..., None], atol=1e-9)
    assert torch.allclose(eps2[..., 3:], eps[..., 3:], atol=1e-9)
    # reflections too (E(3))
    P = torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64))
    eps3 = model.predict_eps(torch.cat([x @ P, h], -1), t, mask)
    assert torch.allclose(eps3[..., :3], eps[..., :3] @ P, atol=1e-9)
    # padding atoms do not influence real ones
    z4 = z.clone()
    z4[1, 8:] = 123.0
    eps4 = model.predict_eps(z4, t, mask)
    assert torch.allclose(eps4[1, :8], eps[1, :8], atol=1e-9)


def test_dense_path_equals_masked_reference_path():
    """No-padding batches take the dense path: the same function and gradients as the masked
    reference, to float64 round-off."""
    model = _small_model(2).double()
    net = model.net
    gen = torch.Generator().manual_seed(4)
    for B, N in ((4, 2), (3, 13)):
        z = torch.randn(B, N, 9, generator=gen, dtype=torch.float64)
        z[..., :3] -= z[..., :3].mean(1, keepdim=True)
        t = torch.rand(B, generator=gen, dtype=torch.float64)
        out = {}
        for dense in (False, True):
            net.dense_path = dense
            net.zero_grad()
            eps = model.predict_eps(z, t)
            (eps ** 2).sum().backward()
            out[dense] = (eps.detach(), [p.grad.clone() for p in net.parameters()])
            with torch.no_grad():   # in-place activations without autograd: same numbers
                assert torch.allclose(model.predict_eps(z, t), eps, atol=1e-12)
        net.dense_path = True
        assert torch.allclose(out[True][0], out[False][0], atol=1e-10)
        for g1, g0 in zip(out[True][1], out[False][1]):
            assert torch.allclose(g1, g0, atol=1e-8)
    # with padding the masked path runs even when the dense one is on
    mask = torch.ones(B, N, dtype=torch.bool)
    mask[0, -3:] = False
    zp = z * mask[..., None]
    zp[..., :3] -= zp[..., :3].sum(1, keepdim=True) / mask.sum(1)[:, None, None]
    zp = zp * mask[..., None]
    a = model.predict_eps(zp, t, mask)
    net.dense_path = False
    assert torch.equal(model.predict_eps(zp, t, mask), a)


def test_bf16_autocast_flag_on_the_model():
    model = load_embedded()
    assert model.autocast_dtype is None
    gen = torch.Generator().manual_seed(0)
    z = torch.randn(6, 15, 9, generator=gen)
    z[..., :3] -= z[..., :3].mean(1, keepdim=True)
    ref = model.predict_eps(z, 0.3)
    fast = load_embedded(autocast="bf16")
    assert fast.autocast_dtype is torch.bfloat16
    out = fast.predict_eps(z, 0.3)
    assert out.dtype == torch.float32 and not torch.equal(out, ref)   # it did run in bf16 ...
    rel = float((out - ref).norm() / ref.norm())
    assert rel < 0.05, rel                                             # ... to bf16 round-off
    assert torch.allclose(out[..., :3].sum(1), torch.zeros(6, 3), atol=1e-4)
    with pytest.raises(ValueError, match="autocast"):
        load_embedded(autocast="fp16")


def test_hooks_answer_for_embedded_model_only():
    from stomax.plugins import AdapterPlugin
    from stomax_adapters import embedded
    plugin = AdapterPlugin(embedded.ADAPTER)  # what the registry registers for the entry point
    model = _small_model()
    z = torch.randn(2, 5, 9)
    eps = plugin.predict_eps(model=model, x_t=z, t=0.5, context={"node_mask": None})
    assert eps.shape == z.shape
    mu, sigma = plugin.schedule(model=model, t=0.25)
    assert math.isclose(float(mu) ** 2 + float(sigma) ** 2, 1.0, rel_tol=1e-6)
    assert plugin.predict_eps(model=object(), x_t=z, t=0.5, context={}) is None
    assert plugin.schedule(model=object(), t=0.5) is None
    assert embedded.ADAPTER.claims(model) and not embedded.ADAPTER.claims(object())


# ----------------------------------------------------------------------------- sampling

def test_ten_molecules_end_to_end_and_batch_size_independence():
    model = _small_model()
    a = sample(model, 10, "default", n_steps=4, seed=3, batch_size=100)
    b = sample(model, 10, "default", n_steps=4, seed=3, batch_size=3)
    assert a["positions"].shape == (10, 29, 3) and a["positions"].dtype == np.float32
    assert a["atom_types"].shape == (10, 29) and a["node_mask"].dtype == bool
    assert np.array_equal(a["node_mask"].sum(1), a["num_atoms"])
    assert np.isfinite(a["positions"]).all()
    np.testing.assert_array_equal(a["positions"], b["positions"])
    np.testing.assert_array_equal(a["atom_types"], b["atom_types"])
    # molecule 5 of a run equals molecule 0 of a run starting at index 5
    c = sample(model, 2, "default", n_steps=4, seed=3, first_index=5)
    np.testing.assert_array_equal(c["positions"][0], a["positions"][5])
    # positions are zero-CoM, padding zero
    m = a["node_mask"]
    com = (a["positions"] * m[..., None]).sum(1) / m.sum(1)[:, None]
    assert np.abs(com).max() < 1e-4
    assert np.all(a["positions"][~m] == 0)
    # another seed or sampler gives other samples
    d = sample(model, 10, "stomax", n_steps=4, seed=3)
    assert not np.allclose(d["positions"], a["positions"])


def test_num_atoms_follow_qm9_histogram():
    n = draw_num_atoms(0, range(4000))
    assert n.min() >= 3 and n.max() <= 29
    assert 17.0 < n.mean() < 19.0  # QM9 mean 18.0
    assert np.array_equal(draw_num_atoms(0, [7, 8]), n[7:9])


def test_grids_stay_on_lattice():
    assert make_grid(1000) == list(range(1000, -1, -1))
    assert make_grid(1000, 10) == list(range(1000, -1, -100))
    g = make_grid(1000, 7)
    assert g[0] == 1000 and g[-1] == 0 and len(g) == 8
    assert make_grid(1000, grid=[1.0, 0.5, 0.0]) == [1000, 500, 0]
    with pytest.raises(Exception):
        make_grid(1000, grid=[1.0, 0.5004, 0.0])
    with pytest.raises(Exception):
        make_grid(1000, grid=[1000, 600, 700, 0])


def test_use_patches_model_sample_and_restores():
    import stomax
    model = _small_model()
    base = model.sample(3, n_steps=3, seed=0)
    ref = sample(model, 3, stomax.sampler("stomax"), n_steps=3, seed=0)
    with stomax.use(model, "stomax"):
        patched = model.sample(3, n_steps=3, seed=0)
    np.testing.assert_array_equal(patched["positions"], ref["positions"])
    after = model.sample(3, n_steps=3, seed=0)
    np.testing.assert_array_equal(after["positions"], base["positions"])
    assert "sample" not in model.__dict__


def test_registered_through_entry_point_and_generic_loop():
    from stomax import loop
    from stomax.noise import PerMoleculeNoise
    from stomax.plugins import get_adapter, get_plugin_manager
    import stomax
    pm = get_plugin_manager()
    if pm.get_plugin("embedded") is None:
        pytest.skip("stomax is not pip-installed here (no entry points); "
                    "run `pip install -e .` to test the plugin registration")
    assert get_adapter("embedded").name == "embedded"
    model = _small_model()
    noise = PerMoleculeNoise(0, [0, 1])
    mask = torch.ones(2, 6, dtype=torch.bool)
    x_T = noise(torch.empty(2, 6, 9), mask, 3)
    chain = loop.Chain(model, stomax.sampler("ddim"), noise=lambda like: noise(like, mask, 3),
                       context={"node_mask": mask}, project=loop.masked_projection(mask, 3))
    x = loop.sample(chain, x_T, [1.0, 0.75, 0.5, 0.25, 0.0])
    assert x.shape == (2, 6, 9) and torch.isfinite(x).all()
    assert torch.allclose(x[..., :3].sum(1), torch.zeros(2, 3), atol=1e-4)


# ----------------------------------------------------------------------------- training

def test_training_timesteps_uniform_and_low_t_mixture():
    from stomax.embedded.train import draw_t, parse_low_t

    # without --low-t the draw is EDM's uniform t and the RNG stream is torch.randint's alone
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    assert torch.equal(draw_t(64, 1000, g1), torch.randint(0, 1001, (64,), generator=g2))
    g = torch.Generator().manual_seed(0)
    t = draw_t(200_000, 1000, g, parse_low_t("0.6,300"))
    assert t.min() == 0 and t.max() == 1000
    # P(t <= 300) = 0.6 + 0.4 * 301/1001
    assert abs(float((t <= 300).float().mean()) - (0.6 + 0.4 * 301 / 1001)) < 0.005
    for bad in ("0.6", "1.5,300", "0.5,-1", "a,b"):
        with pytest.raises(SystemExit, match="--low-t"):
            parse_low_t(bad)
    assert parse_low_t(None) is None


def test_spring_energy_matches_pairwise_sum_and_is_invariant():
    from stomax.embedded.train import SPRING_K0, spring_energy

    g = torch.Generator().manual_seed(1)
    x = torch.randn(3, 7, 3, generator=g, dtype=torch.float64)
    x_hat = x + 0.3 * torch.randn(3, 7, 3, generator=g, dtype=torch.float64)
    e = spring_energy(x, x_hat)
    for b in range(3):   # the written-out double sum, k = 42 exp(-d) / n
        ref = 0.0
        for i in range(7):
            for j in range(7):
                if i != j:
                    d, dh = float((x[b, i] - x[b, j]).norm()), float((x_hat[b, i] - x_hat[b, j]).norm())
                    ref += 0.5 * SPRING_K0 * math.exp(-d) / 7 * (d - dh) ** 2
        assert e[b].item() == pytest.approx(ref, rel=1e-10)
    # only the geometry counts: a rotated / reflected / shifted copy of x costs nothing
    r = _random_rotation(g)
    assert torch.allclose(spring_energy(x, -(x @ r.T) + 2.5), torch.zeros(3, dtype=torch.float64),
                          atol=1e-12)
    # finite gradients, also through the zero-length diagonal
    xh = x_hat.clone().requires_grad_(True)
    spring_energy(x, xh).sum().backward()
    assert torch.isfinite(xh.grad).all() and xh.grad.abs().sum() > 0


def test_training_loss_options_energy_min_snr_and_clip():
    from stomax.embedded.train import clip_threshold, diffusion_loss, spring_energy
    from stomax.embedded.model import remove_mean

    class Fixed(torch.nn.Module):   # a "network" whose eps prediction is a known function of z
        def forward(self, x, h, t, nm):
            return 0.5 * x, 0.25 * h

    sched = Schedule(1000)
    g0 = torch.Generator().manual_seed(3)
    x = remove_mean(torch.randn(4, 6, 3, generator=g0), torch.ones(4, 6, dtype=torch.bool))
    h = torch.randn(4, 6, 6, generator=g0)

    def loss(**kw):
        return diffusion_loss(Fixed(), sched, x, h, torch.Generator().manual_seed(9), **kw)

    # replay the draws to rebuild the loss by hand
    g = torch.Generator().manual_seed(9)
    t = torch.randint(0, 1001, (4,), generator=g)
    ex = remove_mean(torch.randn(4, 6, 3, generator=g), torch.ones(4, 6, dtype=torch.bool))
    eh = torch.randn(4, 6, 6, generator=g)
    mu, sigma = (v.view(4, 1, 1) for v in sched.at(t))
    zx, zh = mu * x + sigma * ex, mu * h + sigma * eh
    px, ph = 0.5 * zx, 0.25 * zh
    ex_err, eh_err = ((px - ex) ** 2).sum((1, 2)) / 54, ((ph - eh) ** 2).sum((1, 2)) / 54
    snr = torch.tensor(sched.alphas2 / (1 - sched.alphas2))[t].float()
    e = spring_energy(x, (zx - sigma * px) / mu)     # x0_hat in the direct form
    parts = {}
    assert loss(parts=parts).item() == pytest.approx((ex_err + eh_err).mean().item(), rel=1e-6)
    assert parts["eps_mse"] == pytest.approx((ex_err + eh_err).mean().item(), rel=1e-6)
    assert loss(energy_weight=0.05).item() == pytest.approx(
        (eh_err + 0.05 * snr * e).mean().item(), rel=1e-4)
    assert loss(energy_weight=0.05, energy_mode="add").item() == pytest.approx(
        (ex_err + eh_err + 0.05 * snr * e).mean().item(), rel=1e-4)
    w = snr.clamp(max=5.0) / snr
    assert loss(min_snr=5.0).item() == pytest.approx(((ex_err + eh_err) * w).mean().item(), rel=1e-6)
    assert (w < 1).any()   # the draw holds low-noise steps that min-SNR down-weights
    with pytest.raises(ValueError, match="energy_mode"):
        loss(energy_weight=0.1, energy_mode="both")
    # gradient clip: a fixed norm, or EDM-style adaptive once 10 norms are known
    assert clip_threshold([5.0] * 20, 1.0) == 1.0
    assert clip_threshold([5.0] * 9) == 1e3
    norms = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0]
    assert clip_threshold(norms) == pytest.approx(1.5 * 5.5 + 2 * float(np.std(norms)))


def test_training_lr_warmup_then_cosine():
    import argparse

    from stomax.embedded.train import lr_at

    a = argparse.Namespace(lr=3e-4, min_lr=1e-5, warmup=100, decay_steps=1100)
    assert lr_at(0, a) == pytest.approx(3e-6) and lr_at(49, a) == pytest.approx(1.5e-4)
    assert lr_at(100, a) == pytest.approx(3e-4)
    assert lr_at(600, a) == pytest.approx(1e-5 + 0.5 * (3e-4 - 1e-5))
    assert lr_at(1100, a) == lr_at(5000, a) == 1e-5


def test_training_resumes_exactly_and_logs_its_phases(tmp_path, one_torch_thread):
    import json

    from stomax.embedded.train import main as train

    common = ["--hidden", "16", "--layers", "1", "--batch-size", "8", "--warmup", "2",
              "--decay-steps", "6", "--log-every", "2", "--low-t", "0.5,100",
              "--energy-loss", "0.05", "--clip-grad", "1.0"]
    straight, split = tmp_path / "straight", tmp_path / "split"
    train(["--out", str(straight), "--max-steps", "6", *common])
    train(["--out", str(split), "--max-steps", "3", *common])
    train(["--out", str(split), "--max-steps", "6", "--device", "auto", *common])  # resumes at 3
    a = torch.load(straight / "ckpt.pt", weights_only=False)
    b = torch.load(split / "ckpt.pt", weights_only=False)
    assert a["step"] == b["step"] == 6
    for part in ("model", "ema"):
        for k in a[part]:
            assert torch.equal(a[part][k], b[part][k]), (part, k)
    phases = [json.loads(l) for l in (split / "phases.jsonl").read_text().splitlines()]
    assert [p["start_step"] for p in phases] == [0, 3]
    assert "--low-t" in phases[1]["argv"]
    for bad, msg in (("gpu", "use cpu, cuda"), ("cuda:7", "sees no CUDA device")):
        if msg == "CUDA is not available" and torch.cuda.is_available():
            continue
        with pytest.raises(SystemExit, match=msg):
            train(["--out", str(tmp_path / "bad"), "--device", bad, *common])
    loss = (split / "loss.csv").read_text().splitlines()
    assert loss[0] == "step,wall_s,loss,lr,eps_mse" and [r.split(",")[0] for r in loss[1:]] == ["2", "4", "6"]
    for bad, msg in ((["--energy-loss", "-1"], "--energy-loss"), (["--min-snr", "0"], "--min-snr"),
                     (["--clip-grad", "-2"], "--clip-grad")):
        with pytest.raises(SystemExit, match=msg):
            train(["--out", str(tmp_path / "bad"), *common, *bad])


def test_learning_curve_rows_from_a_bench_run(tmp_path):
    import csv

    from click.testing import CliRunner

    from stomax.bench.cli import bench_command
    from stomax.embedded.curve import _append, plot_curve, read_curve, rows_from_bench

    out = tmp_path / "b"
    res = CliRunner().invoke(bench_command, ["--model", "embedded", "--samplers", "default,stomax",
                                             "--n-samples", "3", "--steps", "2", "--no-progress",
                                             "--no-data-row", "--out", str(out)])
    assert res.exit_code == 0, res.output
    rows = rows_from_bench(out)
    info = load_embedded().info
    assert [r["sampler"] for r in rows] == ["default", "stomax"]
    assert all(r["step"] == info["steps"] and r["n_molecules"] == 3 and r["n_steps"] == 2 for r in rows)
    curve = tmp_path / "curve.csv"
    _append(rows, curve)
    back = read_curve(curve)
    assert [r["sampler"] for r in back] == ["default", "stomax"] and back[0]["n_molecules"] == 3.0
    assert list(csv.reader(open(curve)))[0][0] == "step"
    assert plot_curve(tmp_path / "c.png", curve).exists()


def test_what_batching_changes_and_what_it_does_not():
    """The README's determinism statement on the shipped model: a batch of another size gives
    every molecule the same draws (atom count, noise), so the same atom counts; positions move
    only by float round-off grown over the chain (here 30 steps)."""
    from stomax.embedded.loader import load_embedded

    model = load_embedded()
    a = sample(model, 8, "stomax", n_steps=30, seed=4, batch_size=1)
    b = sample(model, 8, "stomax", n_steps=30, seed=4, batch_size=8)
    c = sample(model, 8, "stomax", n_steps=30, seed=4, batch_size=8)
    assert np.array_equal(a["num_atoms"], b["num_atoms"]) and np.array_equal(a["node_mask"], b["node_mask"])
    for k in b:  # the same batching: bit for bit
        assert np.array_equal(b[k], c[k])
    d = float(np.abs(a["positions"] - b["positions"]).max())
    print(f"\nembedded, 30 steps: batch 1 vs 8 max |position diff| {d:.2e} A")
    assert d < 1e-3
