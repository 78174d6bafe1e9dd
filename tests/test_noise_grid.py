"""Per-molecule noise, zero-CoM projection, lattice grids and SNR checks."""
import pytest
import torch

import stomax
from stomax.loop import masked_projection
from stomax.errors import SamplerValueError
from stomax.grid import check_grid, check_snr_increasing, lattice_grid
from stomax.noise import GlobalNoise, PerMoleculeNoise, remove_mean


def masks(counts, n_max):
    return (torch.arange(n_max)[None, :] < torch.tensor(counts)[:, None])


def test_per_molecule_noise_independent_of_batch_and_padding():
    counts = [3, 5, 2, 7]
    big = PerMoleculeNoise(7, range(4))(torch.zeros(4, 9, 8), masks(counts, 9))
    for i, n in enumerate(counts):
        alone = PerMoleculeNoise(7, [i])(torch.zeros(1, n, 8), masks([n], n))
        torch.testing.assert_close(big[i, :n], alone[0], rtol=0, atol=0)
        assert (big[i, n:] == 0).all()
    other_order = PerMoleculeNoise(7, [3, 1])(torch.zeros(2, 7, 8), masks([7, 5], 7))
    torch.testing.assert_close(other_order[0, :7], big[3, :7], rtol=0, atol=0)


def test_noise_positions_zero_com_features_not():
    z = PerMoleculeNoise(0, range(3))(torch.zeros(3, 6, 5), masks([6, 4, 2], 6), n_com_dims=3)
    m = masks([6, 4, 2], 6)[..., None].float()
    assert (z[..., :3] * m).sum(1).abs().max() < 1e-6
    assert (z[..., 3:] * m).sum(1).abs().max() > 1e-3
    g = GlobalNoise()(torch.zeros(3, 6, 5), masks([6, 4, 2], 6))
    assert (g[..., :3] * m).sum(1).abs().max() < 1e-6 and (g * (1 - m)).abs().max() == 0


def test_different_seeds_differ():
    a = PerMoleculeNoise(0, [0])(torch.zeros(1, 4, 3))
    b = PerMoleculeNoise(1, [0])(torch.zeros(1, 4, 3))
    assert not torch.equal(a, b)


def test_step_then_projection_keeps_mask_and_com():
    torch.manual_seed(0)
    m = masks([4, 2], 5)
    x = remove_mean(torch.randn(2, 5, 6) * m[..., None], m, 3)
    eps = remove_mean(torch.randn(2, 5, 6) * m[..., None], m, 3)
    z = GlobalNoise()(x, m)
    out = masked_projection(m, 3)(stomax.sampler("stomax").step(x, eps, 0.6, 0.8, 0.8, 0.6, z))
    assert (out[~m] == 0).all()
    assert out[..., :3].sum(1).abs().max() < 1e-5


def test_lattice_grids():
    assert lattice_grid(1000, 10) == list(range(1000, -1, -100))
    g = lattice_grid(1000, 300)
    assert len(g) == 301 and g[0] == 1000 and g[-1] == 0 and all(a > b for a, b in zip(g, g[1:]))
    assert lattice_grid(1000) == list(range(1000, -1, -1))
    with pytest.raises(SamplerValueError, match="at most 1000"):
        lattice_grid(1000, 2000)
    with pytest.raises(SamplerValueError, match=">= 1"):
        lattice_grid(1000, 0)


def test_grid_must_decrease():
    with pytest.raises(SamplerValueError, match="strictly decrease"):
        check_grid([1.0, 0.5, 0.5, 0.0])
    with pytest.raises(SamplerValueError, match="strictly decrease"):
        check_grid([0.0, 0.5, 1.0])


def test_snr_check_allows_bfn_sigma_rising():
    """BFN: sigma_t = sqrt(mu(1-mu)) rises then falls; SNR still increases: accepted."""
    s1 = 0.001
    ts = torch.linspace(0, 1, 11, dtype=torch.float64)
    mu = 1 - s1 ** (2 * ts)
    sigma = (mu * (1 - mu)).sqrt()
    assert (sigma[1:] > sigma[:-1]).any() and (sigma[1:] < sigma[:-1]).any()
    check_snr_increasing(mu, sigma)
    with pytest.raises(SamplerValueError, match="signal-to-noise"):
        check_snr_increasing(mu.flip(0), sigma.flip(0), grid_desc=list(ts.flip(0).tolist()))
