"""Size-bucketed sampling of padded upstreams (EDM, UniGEM(EDM)): molecule i is the same whether
sampled padded, bucketed or alone, to float round-off (SPEC 5, "Testing exactness": a random
network is chaotic, so per step from the same state, and over whole chains with it tamed)."""
from __future__ import annotations

import pytest
import torch

import stomax
from stomax.buckets import buckets, unbucket

SIZES = (4, 9, 6, 9, 4, 7)  # molecules of four atom counts, padded to N
N = 10


def masks(sizes=SIZES, n=N):
    nm = torch.zeros(len(sizes), n, 1)
    for i, k in enumerate(sizes):
        nm[i, :k] = 1
    em = (nm.view(-1, n, 1) * nm.view(-1, 1, n) * (1 - torch.eye(n))).view(-1, 1)
    return nm, em


# --------------------------------------------------------------------------- no checkout

def test_buckets_group_rows_by_atom_count():
    nm, _ = masks()
    plan = buckets(nm)
    assert [(r.tolist(), n) for r, n in plan] == [([0, 4], 4), ([2], 6), ([5], 7), ([1, 3], 9)]
    assert buckets(nm, enabled=False) is None
    assert buckets(torch.ones(3, 5, 1)) is None  # nothing to gain
    holes = nm.clone()
    holes[0, 0] = 0  # not a prefix mask: left padded
    assert buckets(holes) is None


def test_unbucket_restores_shapes_and_order():
    nm, _ = masks()
    plan = buckets(nm)
    parts = [(torch.full((len(r), n, 3), float(n)), {"categorical": torch.ones(len(r), n, 5)},
              torch.full((len(r), 2), float(n))) for r, n in plan]
    x, h, per_mol = unbucket(parts, plan, len(SIZES), N)
    assert x.shape == (6, N, 3) and h["categorical"].shape == (6, N, 5) and per_mol.shape == (6, 2)
    for i, k in enumerate(SIZES):
        assert (x[i, :k] == k).all() and (x[i, k:] == 0).all() and (per_mol[i] == k).all()


# ------------------------------------------------------------------------- on upstreams



def _models():
    from conftest import upstream_repo
    import upstream_models

    out = {}
    for name in ("edm", "unigem"):
        try:
            root = upstream_repo(name)
        except pytest.skip.Exception:
            continue
        args = upstream_models.tiny_args(name, timesteps=200)
        model = upstream_models.build_model(root, args, seed=4, flavour=name)[0]
        out[name] = (root, model)
    return out


@pytest.fixture(scope="module")
def upstream():
    from stomax import compat

    models = _models()
    if not models:
        pytest.skip("STOMAX_EDM_REPO / STOMAX_UNIGEM_REPO not set: no upstream checkout to bucket")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield models
    torch.set_num_threads(threads)
    for root, _ in models.values():
        compat.forget_checkout(root)


def _sample(model, nm, em, *, bucket, first=0, n_steps=None):
    options = {"bucket": bucket, **({"n_steps": n_steps} if n_steps else {})}
    with stomax.use(model, "stomax", rng="per_molecule", seed=3, options=options) as active:
        active.molecules_seen = first
        with torch.no_grad():
            return model.sample(nm.shape[0], nm.shape[1], nm, em, None)[:2]


@pytest.mark.integration
@pytest.mark.parametrize("name", ["edm", "unigem"])
def test_one_step_padded_equals_bucketed(upstream, name):
    """Per step from the same z_t (random network): the network's eps and the step of molecule
    i agree between the padded batch and its bucket to float32 round-off."""
    if name not in upstream:
        pytest.skip(f"no {name} checkout")
    _, model = upstream[name]
    nm, em = masks()
    torch.manual_seed(0)
    width = 3 + model.in_node_nf
    z = torch.randn(len(SIZES), N, width) * nm
    z[..., :3] -= (z[..., :3].sum(1, keepdim=True) / nm.sum(1, keepdim=True)) * nm
    if getattr(model, "atom_type_pred", False):  # UniGEM's head: the type channels are all 1 on input
        z[..., 3:] = nm.expand(-1, -1, width - 3)
    t = torch.full((len(SIZES), 1), 0.5)
    worst = 0.0
    with torch.no_grad():
        full = model.phi(z, t, nm, em, None)
        full = full[0] if isinstance(full, tuple) else full
        for rows, n in buckets(nm):
            sub_nm = nm[rows, :n]
            sub_em = (sub_nm.view(-1, n, 1) * sub_nm.view(-1, 1, n) * (1 - torch.eye(n))).view(-1, 1)
            part = model.phi(z[rows, :n], t[rows], sub_nm, sub_em, None)
            part = part[0] if isinstance(part, tuple) else part
            ref = full[rows, :n]
            worst = max(worst, float((part - ref).abs().max() / ref.abs().max().clamp(min=1e-12)))
    print(f"\n{name}: eps padded vs bucketed, one network call, max relative |diff| {worst:.2e}")
    assert worst < 1e-5


@pytest.mark.integration
@pytest.mark.parametrize("name", ["edm", "unigem"])
def test_tamed_chain_padded_bucketed_alone(upstream, name):
    """Whole 200-step chains with the network tamed: every molecule is the same padded, bucketed
    and sampled alone (per-molecule noise), to round-off; atom types identical."""
    if name not in upstream:
        pytest.skip(f"no {name} checkout")
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from test_adapter_edm_integration import tame

    _, model = upstream[name]
    tame(model)
    try:
        nm, em = masks()
        x_pad, h_pad = _sample(model, nm, em, bucket=False)
        x_bkt, h_bkt = _sample(model, nm, em, bucket=True)
        one_nm, one_em = masks(SIZES[3:4])
        x_one, h_one = _sample(model, one_nm, one_em, bucket=True, first=3)
    finally:
        del model.phi
    d = float((x_pad - x_bkt).abs().max())
    d1 = float((x_pad[3] - x_one[0]).abs().max())
    print(f"\n{name}: tamed 200-step chain, padded vs bucketed max |diff| {d:.2e}, vs alone {d1:.2e}")
    assert d < 1e-4 and d1 < 1e-4
    assert torch.equal(h_pad["categorical"], h_bkt["categorical"])
    assert torch.equal(h_pad["categorical"][3], h_one["categorical"][0])
    assert (x_bkt * (1 - nm)).abs().max() == 0  # padding stays zero, as upstream returns it


@pytest.mark.integration
def test_global_rng_is_not_bucketed_unless_asked(upstream):
    """With rng='global' (the upstream RNG stream) bucketing would change the draws: off by
    default, reproducible when asked."""
    name = next(iter(upstream))
    _, model = upstream[name]
    nm, em = masks()

    def run(options):
        torch.manual_seed(5)
        with stomax.use(model, "default", options=options), torch.no_grad():
            return model.sample(nm.shape[0], N, nm, em, None)[0]

    native = run({"bucket": False})
    assert torch.equal(run({}), native)  # auto: global RNG is never bucketed
    again = run({"bucket": True})
    assert torch.equal(again, run({"bucket": True})) and not torch.equal(again, native)
