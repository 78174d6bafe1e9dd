"""Property-conditioned EDM models (``args.conditioning``) on the real upstream code
(``STOMAX_EDM_REPO``), random or briefly trained tiny weights.

* exactness: ``default`` reproduces upstream's own conditional sampler (``qm9.sampling.sample``
  drawing the context from ``prop_dist`` on the global RNG) to round-off, through the patch and
  through ``sample_molecules(rng="global")``;
* the context reaches every network call -- each step, each bucket (rows cut to the bucket),
  and the final t = 0 decode -- with the molecule's own value;
* per-molecule targets from ``(seed, index)``: the same whatever the batching;
* ``stomax bench`` on a conditional model: targets in the shards and the SDF, ``MAE(alpha)``
  with ``--classifier``, the Data row's L-bound, and the note without a classifier.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

import stomax
import upstream_models
from stomax import compat
from stomax_adapters import edm as edm_mod
from test_adapter_edm_integration import tame

pytestmark = pytest.mark.integration


@pytest.fixture(autouse=True, scope="module")
def one_thread(one_torch_thread):
    """Every test of this module runs torch on one thread (see conftest)."""


def cond_args(**kw):
    return upstream_models.tiny_args("edm", "qm9_second_half", conditioning=["alpha"], context_node_nf=1,
                                     filter_n_atoms=None, **kw)


@pytest.fixture(scope="module")
def cond(tmp_path_factory):
    """A conditional random-weight EDM (T = 1000) saved in EDM's layout and loaded by the adapter."""
    from conftest import upstream_repo

    root = upstream_repo("edm")
    args = cond_args(timesteps=1000)
    model, _, _ = upstream_models.build_model(root, args, seed=1)
    out = tmp_path_factory.mktemp("cond") / "model"
    upstream_models.save_model_dir(model, args, out)
    loaded = edm_mod.ADAPTER.load_model(out, root)
    yield root, out, loaded
    compat.forget_checkout(root)


def test_loaded_with_upstreams_property_distribution(cond):
    _, _, loaded = cond
    d = loaded.prop_dist
    assert d.properties == ["alpha"] and d.normalizer is not None
    # EDM's normaliser of alpha: the validation split's mean and mean absolute deviation (Bohr^3)
    assert abs(float(d.normalizer["alpha"]["mean"]) - 75.37) < 0.05
    assert abs(float(d.normalizer["alpha"]["mad"]) - 6.27) < 0.05
    assert loaded.describe["conditioning"] == ["alpha"] and loaded.describe["dataset"] == "qm9"
    assert loaded.describe["upstream_dataset"] == "qm9_second_half"


def test_default_reproduces_upstreams_own_conditional_sampler(cond):
    """Same seed, global RNG: EDM's ``qm9.sampling.sample`` (its context from ``prop_dist``)
    natively and under ``default`` agree to round-off over a full 1000-step chain."""
    root, _, loaded = cond
    m, args = loaded.module, loaded.args
    tame(m)
    try:
        nodes = torch.tensor([5, 9, 7])
        runs = []
        for patched in (False, True):
            torch.manual_seed(4)
            with (stomax.use(m, "default") if patched else torch.no_grad()):
                one_hot, _, x, node_mask = loaded.sample_fn(args, "cpu", m, loaded.dataset_info,
                                                            prop_dist=loaded.prop_dist, nodesxsample=nodes)
            runs.append((x, one_hot, torch.randn(1)))  # the RNG after: the same draws were made
        (x0, h0, r0), (x1, h1, r1) = runs
        d = (x0 - x1).abs().max().item()
        print(f"conditional EDM default vs native, tamed 1000-step chain: max |diff| x {d:.2e}")
        assert d < 1e-4 and torch.equal(h0, h1) and torch.equal(r0, r1)
        # and through the bench path: sample_molecules(rng="global") is upstream's order too
        torch.manual_seed(7)
        nodes = loaded.nodes_dist.sample(3)
        context = loaded.prop_dist.sample_batch(nodes)
        _, _, x_native, _ = loaded.sample_fn(args, "cpu", m, loaded.dataset_info, prop_dist=loaded.prop_dist,
                                             nodesxsample=nodes, context=context)
        ours = edm_mod.ADAPTER.sample_molecules(loaded, 3, stomax.sampler("default"), seed=7, rng="global",
                                                batch_size=3)
        norm = loaded.prop_dist.normalizer["alpha"]
        want = (context[:, 0].double() * float(norm["mad"]) + float(norm["mean"])).numpy()
        assert np.allclose(ours["target_alpha"], want, rtol=0, atol=1e-9)
        assert np.abs(ours["positions"] - x_native.numpy()).max() < 1e-4
    finally:
        del m.phi  # untamed again (tame() set an instance attribute)


def test_context_reaches_every_network_call_buckets_and_the_decode(cond):
    """Under stomax with buckets (each atom count at its own size), every phi call -- each step
    and the t = 0 decode -- gets the context rows of exactly its bucket's molecules."""
    root, _, loaded = cond
    m = loaded.module
    m.T = 10
    calls, phi = [], m.phi

    def spy(x, t, node_mask, edge_mask, context):
        calls.append((x.shape[:2], None if context is None else context.clone(), node_mask.clone()))
        return phi(x, t, node_mask, edge_mask, context)

    m.phi = spy
    try:
        res = edm_mod.ADAPTER.sample_molecules(loaded, 4, stomax.sampler("stomax"), seed=3, batch_size=4,
                                               bucket=True)
    finally:
        del m.phi
        m.T = 1000
    n_atoms = res["node_mask"].sum(1)
    sizes = sorted(set(n_atoms.tolist()))
    assert len(sizes) > 1, "the draw should give several atom counts"
    # T steps + the decode for every bucket
    assert len(calls) == (10 + 1) * len(sizes)
    norm = loaded.prop_dist.normalizer["alpha"]
    want = (res["target_alpha"] - float(norm["mean"])) / float(norm["mad"])
    for shape, ctx, nm in calls:
        assert ctx is not None and ctx.shape == (*shape, 1)
        rows = [i for i in range(4) if n_atoms[i] == shape[1]]
        assert len(rows) == shape[0]
        # each real atom carries its molecule's normalised target, padding zero
        assert torch.allclose(ctx[..., 0], torch.tensor(want[rows], dtype=ctx.dtype)[:, None] * nm[..., 0],
                              atol=1e-6)


def test_targets_are_per_molecule_and_buckets_change_only_round_off(cond):
    _, _, loaded = cond
    m = loaded.module
    m.T = 50
    tame(m)
    try:
        smp = stomax.sampler("stomax")
        a = edm_mod.ADAPTER.sample_molecules(loaded, 5, smp, seed=5, batch_size=5, bucket=True)
        b = edm_mod.ADAPTER.sample_molecules(loaded, 3, smp, seed=5, first_index=2, batch_size=2, bucket=False)
    finally:
        del m.phi
        m.T = 1000
    assert a["target_alpha"].shape == (5,) and np.array_equal(a["target_alpha"][2:], b["target_alpha"])
    assert np.array_equal(a["node_mask"][2:], b["node_mask"])
    assert np.abs(a["positions"][2:] - b["positions"]).max() < 1e-4
    # the targets lie where upstream's distribution puts molecules of that size
    for t, n in zip(a["target_alpha"], a["node_mask"].sum(1)):
        lo, hi = (float(v) for v in loaded.prop_dist.distributions["alpha"][int(n)]["params"])
        assert lo <= t <= hi


@pytest.fixture(scope="module")
def classifier(tmp_path_factory):
    from conftest import upstream_repo
    from stomax.demo import write_classifier_demo

    out = tmp_path_factory.mktemp("cls") / "alpha"
    res = write_classifier_demo(upstream_repo("edm"), out, "alpha", train_steps=30, nf=16, n_layers=2,
                                progress=False)
    assert res["files"] == ["args.pickle", "best_checkpoint.npy"]
    return out


def test_bench_on_a_conditional_model(cond, classifier, tmp_path):
    from rdkit import Chem

    from stomax.bench import run_bench
    from stomax.bench.store import Store

    root, model_dir, _ = cond
    args = cond_args(timesteps=20)
    m, _, _ = upstream_models.build_model(root, args, seed=2)
    upstream_models.save_model_dir(m, args, tmp_path / "m20")
    common = dict(model=f"edm:{tmp_path / 'm20'}", checkout=str(root), samplers="default,stomax", n_samples=6,
                  progress=False, echo=lambda s: None, molecules=0)
    res = run_bench(out=tmp_path / "b", batch_size=4, classifier=str(classifier), **common)
    md = res["markdown"]
    print(md)
    header = next(ln for ln in md.splitlines() if ln.startswith("| Sampler"))
    assert "MAE(alpha)" in header
    data = next(ln for ln in md.splitlines() if ln.startswith("| Data"))
    assert float(data.split("|")[-3]) > 0  # the classifier's MAE on real molecules (L-bound)
    for r in res["rows"]:
        pm = r["property_mae"]
        assert pm["property"] == "alpha" and pm["n"] + pm["n_excluded"] == 6
        assert pm["mae"] is None or pm["mae"] > 0
    assert "EDM's L-bound" in md and "MAE(alpha) in Bohr^3" in md
    # the targets are in the shards and the SDF
    store = Store(tmp_path / "b")
    shards = sorted((tmp_path / "b" / "shards").rglob("*.npz"))
    with np.load(shards[0]) as z:
        targets = z["target_alpha"]
    assert targets.shape == (6,)
    sdf = next((tmp_path / "b" / "molecules").glob("default*.sdf"))
    mols = [mm for mm in Chem.SDMolSupplier(str(sdf), sanitize=False, removeHs=False)]
    assert [float(mm.GetProp("stomax_target_alpha")) for mm in mols] == pytest.approx(targets, rel=1e-5)
    del store
    # another batch size draws the same targets; without a classifier the table says what is missing
    res2 = run_bench(out=tmp_path / "b2", batch_size=6, **common)
    shards2 = sorted((tmp_path / "b2" / "shards").rglob("*.npz"))
    with np.load(shards2[0]) as z:
        assert np.array_equal(z["target_alpha"], targets)
    assert "MAE(alpha)" not in res2["markdown"].split("\n\n")[1]
    assert "the MAE needs a property classifier: --classifier DIR" in res2["markdown"]


def test_a_bad_classifier_directory_is_one_line(cond, tmp_path):
    from stomax.conditional import ConditionalError, PropertyMAE

    with pytest.raises(ConditionalError, match="not a property classifier of EDM's qm9/property_prediction"):
        PropertyMAE(cond[0], tmp_path)


def test_unigem_conditional_model_gets_its_context_everywhere(tmp_path):
    """UniGEM's conditional models (``--conditioning alpha``, no property head) are EDM's path:
    loaded with UniGEM's own property distribution, every network call of the patched chain and
    the decode gets the molecule's context, and the targets are the same per-molecule draws."""
    from conftest import upstream_repo
    from stomax_adapters import unigem

    root = upstream_repo("unigem")
    args = upstream_models.tiny_args("unigem", "qm9_second_half", conditioning=["alpha"], context_node_nf=1,
                                     property_pred=0, filter_n_atoms=None, timesteps=20)
    try:
        m, _, _ = upstream_models.build_model(root, args, flavour="unigem")
        upstream_models.save_model_dir(m, args, tmp_path / "m")
        loaded = unigem.ADAPTER.load_model(tmp_path / "m", root)
        seen, phi = [], loaded.module.phi

        def spy(x, t, node_mask, edge_mask, context, *a, **k):
            seen.append(None if context is None else context.shape[:2] == x.shape[:2])
            return phi(x, t, node_mask, edge_mask, context, *a, **k)

        loaded.module.phi = spy
        res = unigem.ADAPTER.sample_molecules(loaded, 4, stomax.sampler("stomax"), seed=1, batch_size=4)
    finally:
        compat.forget_checkout(root)
    n_sizes = len(set(res["node_mask"].sum(1).tolist()))
    assert len(seen) == 21 * n_sizes and all(s is True for s in seen)
    assert loaded.describe["conditioning"] == ["alpha"] and res["target_alpha"].shape == (4,)
