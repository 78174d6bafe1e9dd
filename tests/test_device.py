"""Every sampling path on a simulated accelerator (:mod:`simdevice`: torch's meta device, host
reads counted), so what would break or stall on a GPU fails here on the CPU:

* a stray CPU tensor meeting the model's device raises (meta mixes like CUDA);
* the host reads stomax makes while a chain runs do not grow with the number of steps: 0 per
  step, for every sampler, global and per-molecule noise, float and per-molecule tensor
  coefficients, with and without EDM's ``n_steps``;
* the reads it does make per chain are few (grid validation, the finiteness flag at the end,
  the mask once, the results once).

Reads inside an upstream checkout's own code (EDM's network checks its output for NaN every
call) are counted apart and reported, not asserted: they are upstream's.
"""
from __future__ import annotations

import os
import warnings

import pytest
import torch

import stomax
from stomax import loop, plugins
from stomax.adapter import Adapter
from stomax.hookspecs import hookimpl
from simdevice import META, SimulatedDevice, constant, to_meta

SAMPLERS = ["default", "stomax", "ddim", "interp(p_prime=0.5)", "dpmpp_2m", "dpmpp_2m_sde", "sa_solver", "heun"]


def _sampler(spec: str):
    if "(" not in spec:
        return stomax.sampler(spec)
    name, rest = spec[:-1].split("(")
    key, value = rest.split("=")
    return stomax.sampler(name, **{key: float(value)})


def _stomax_reads(run, steps=(4, 8)) -> dict[int, list]:
    """``run(n_steps)`` under the simulated device at two chain lengths -> stomax's reads."""
    out = {}
    for n in steps:
        with SimulatedDevice() as sim, warnings.catch_warnings():
            warnings.simplefilter("ignore")
            run(n)
        out[n] = sorted(r.where for r in sim.by_owner("stomax"))
    return out


def _assert_zero_per_step(reads: dict, per_chain_max: int):
    (n1, r1), (n2, r2) = sorted(reads.items())
    assert r1 == r2, (f"stomax reads the device per step: {len(r1)} reads at {n1} steps, {len(r2)} at "
                      f"{n2}:\n  " + "\n  ".join(sorted(set(r2) - set(r1)) or r2))
    assert len(r2) <= per_chain_max, f"{len(r2)} host reads per chain: {r2}"


# ------------------------------------------------------------------ the harness itself

class _LinearModel:
    """x0 ~ N(0, I): eps_hat = sigma x / (mu^2 + sigma^2), on whatever device x is."""


class _LinearAdapter(Adapter):
    name = "linear-device-test"

    def claims(self, target):
        return isinstance(target, _LinearModel)

    def predict_eps(self, model, x_t, t, context):
        mu, sigma = self.schedule(model, t)
        return sigma * x_t / (mu * mu + sigma * sigma)

    def schedule(self, model, t):
        if isinstance(t, torch.Tensor):  # per-molecule (B, 1, 1) model times on the device
            return torch.cos(t * 1.5), torch.sin(t * 1.5)
        import math
        return math.cos(float(t) * 1.5), math.sin(float(t) * 1.5)


@pytest.fixture
def linear():
    adapter = _LinearAdapter()
    plugins.register(adapter, name=adapter.name)
    yield _LinearModel()
    plugins.unregister(adapter)


def test_the_harness_fails_where_a_gpu_would(linear):
    """The simulation can fail: a CPU noise tensor meets the device state, and a sampler plugin
    that reads the device every step is counted once per step."""
    x = torch.randn(2, 4, 3, device=META)
    chain = loop.Chain(linear, stomax.sampler("stomax"), noise=lambda like: torch.randn(like.shape))
    with SimulatedDevice(), pytest.raises(RuntimeError, match="device"):
        loop.sample(chain, x, [1.0, 0.5, 0.0])

    class Reader:
        @hookimpl
        def step(self, state, eps_hat, coeffs, noise, sampler):
            if getattr(sampler, "name", None) != "reader":
                return None
            bool(state.x_t.abs().max() > 1e6)  # a host read, as an eager check would do
            from stomax.samplers import StepOutput
            return StepOutput(state.x_t * 0.9, state.x_t)

    class ReaderSampler:
        name = "reader"

        def label(self):
            return "reader"

    plugin = Reader()
    plugins.register(plugin, name="reader-test")
    try:
        chain = loop.Chain(linear, ReaderSampler(), noise=lambda like: torch.randn(like.shape, device=like.device))
        with SimulatedDevice() as sim:
            loop.sample(chain, x, [1.0, 0.75, 0.5, 0.25, 0.0])
    finally:
        plugins.unregister(plugin)
    assert len([r for r in sim.reads if r.owner == "test"]) == 4  # one per step, seen


@pytest.mark.parametrize("coeffs", ["float", "tensor"])
@pytest.mark.parametrize("sampler", SAMPLERS)
def test_loop_chain_reads_nothing_per_step(linear, sampler, coeffs):
    """stomax.loop.sample on device states: float schedule values (a host table) and
    per-molecule (B, 1, 1) device tensors (as EDM passes them); per-molecule noise."""
    from stomax.noise import PerMoleculeNoise

    B, N = 3, 5
    mask = torch.ones(B, N, dtype=torch.bool, device=META)
    like = torch.empty(B, N, 3, device=META)

    def run(n):
        noise = PerMoleculeNoise(0, range(B))
        chain = loop.Chain(linear, _sampler(sampler), noise=lambda _l: noise(like, mask, 3),
                           context={"node_mask": mask}, project=loop.masked_projection(mask, 3))
        grid = [k / n for k in range(n, 0, -1)] + [0.02]
        if coeffs == "tensor":  # schedule values made on the device (constants of the model)
            table, times = {}, []
            for t in grid:
                mu, sigma = _LinearAdapter().schedule(linear, t)
                times.append(constant(torch.full((B, 1, 1), float(t))))
                table[id(times[-1])] = (constant(torch.full((B, 1, 1), mu)), constant(torch.full((B, 1, 1), sigma)))
            grid = times
            chain.schedule = lambda t: table[id(t)]
        state = loop.ChainState()
        x = loop.sample(chain, noise(like, mask, 3), grid, state=state)
        assert x.device.type == "meta" and state.nfe == (2 * n - 1 if sampler == "heun" else n)

    reads = _stomax_reads(run)
    _assert_zero_per_step(reads, per_chain_max=3)  # validation (tensor coefficients), mask once, final flag


@pytest.mark.parametrize("sampler", SAMPLERS)
def test_embedded_sampling_on_device(sampler):
    from stomax.embedded.loader import load_embedded
    from stomax.embedded.sample import sample

    model = to_meta(load_embedded())
    assert model.device.type == "meta"

    def run(n):
        out = sample(model, 4, _sampler(sampler), n_steps=n, seed=0, batch_size=4, num_atoms=[6] * 4)
        assert out["positions"].shape == (4, 29, 3)

    # per chain: the mask once (noise), the finiteness flag once, the results once
    _assert_zero_per_step(_stomax_reads(run), per_chain_max=3)


def test_third_party_toy_adapter_on_device(tmp_path):
    import importlib
    import sys

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "thirdparty"))
    try:
        toy_adapter = importlib.import_module("toy_stomax_adapter")
    finally:
        sys.path.pop(0)
    (tmp_path / "toydiff").mkdir()
    (tmp_path / "toydiff" / "model.py").write_text(toy_adapter.TOY_MODULE_SOURCE)
    (tmp_path / "toydiff" / "__init__.py").write_text("")
    sys.path.insert(0, str(tmp_path))
    plugins.register(toy_adapter.ADAPTER, name="toy-device-test")
    try:
        from stomax.adapter import LoadedModel

        net = importlib.import_module("toydiff.model").ToyDiffusion(T=6)
        net.device = META
        toy = LoadedModel(toy_adapter.ADAPTER, net)

        def run(n):
            out = toy_adapter.ADAPTER.sample_molecules(toy, 3, "stomax", n_steps=n, seed=0)
            assert out["positions"].shape == (3, 4, 3)
        _assert_zero_per_step(_stomax_reads(run), per_chain_max=2)
    finally:
        plugins.unregister(toy_adapter.ADAPTER)
        sys.path.remove(str(tmp_path))
        sys.modules.pop("toydiff.model", None)
        sys.modules.pop("toydiff", None)


# ------------------------------------------------------------------- upstream checkouts

def _edm_like(repo, flavour, timesteps=16, **overrides):
    from stomax import demo

    args = demo.tiny_args(flavour, timesteps=timesteps, nf=16, **overrides)
    return to_meta(demo.build_model(repo, args, flavour=flavour)[0])


@pytest.mark.integration
@pytest.mark.parametrize("flavour", ["edm", "unigem"])
@pytest.mark.parametrize("rng", ["global", "per_molecule"])
@pytest.mark.parametrize("options", [{}, {"n_steps": 4}], ids=["native-grid", "n_steps"])
def test_patched_edm_unigem_on_device(flavour, rng, options, one_torch_thread):
    """The patched per-step method inside upstream's own sample(): T = 8 vs 16 upstream
    iterations (with n_steps=4: 4 real steps of 8 or 16 iterations)."""
    from conftest import upstream_repo

    repo = upstream_repo(flavour)
    models = {T: _edm_like(repo, flavour, timesteps=T) for T in (8, 16)}
    B, N = 3, 6
    for sampler in ("default", "stomax", "sa_solver", "heun"):
        counts, upstream = {}, {}
        for T, model in models.items():
            with SimulatedDevice() as sim, warnings.catch_warnings():
                warnings.simplefilter("ignore")
                node_mask = torch.ones(B, N, 1, device=META)
                edge_mask = torch.ones(B * N * N, 1, device=META)
                with stomax.use(model, sampler, rng=rng, seed=0, options=options), torch.no_grad():
                    x = model.sample(B, N, node_mask, edge_mask, None)[0]
            assert x.device.type == "meta"
            counts[T] = sorted(r.where for r in sim.by_owner("stomax"))
            upstream[T] = len(sim.by_owner("upstream"))
        _assert_zero_per_step(counts, per_chain_max=6)
        print(f"{flavour} {sampler} {rng} {options}: upstream's own code reads the device "
              f"{(upstream[16] - upstream[8]) / 8:.1f} times per iteration")


@pytest.mark.integration
@pytest.mark.parametrize("rng", ["global", "per_molecule"])
def test_geobfn_on_device(rng, one_torch_thread):
    from conftest import upstream_repo
    from stomax_adapters import geobfn

    mod = geobfn.import_bfn_base(upstream_repo("geobfn"))
    torch.manual_seed(0)
    model = geobfn.build_model(mod.bfn4MolEGNN, 16, 16, n_layers=2, sample_steps=10)
    to_meta(model.eval())
    sizes = (3, 5)
    seg = torch.cat([torch.full((n,), k, dtype=torch.long) for k, n in enumerate(sizes)]).to(META)
    edges = geobfn._full_edges(sizes).to(META)
    for sampler in ("default", "stomax", "ddim", "dpmpp_2m_sde", "heun"):
        def run(n):
            with stomax.use(model, sampler, rng=rng), torch.no_grad():
                traj = model(int(seg.numel()), edges, sample_steps=n, segment_ids=seg)
            assert traj[-1][0].device.type == "meta"
        # per chain: molecule count, per-molecule ids (rng), final flag, the collapse check
        _assert_zero_per_step(_stomax_reads(run), per_chain_max=4)


@pytest.mark.integration
@pytest.mark.parametrize("head", [1, 0], ids=["type-head", "charge-bfn"])
@pytest.mark.parametrize("method", ["sample_bfn", "sample_bfn_optimal_sampling"])
def test_unigem_bfn_on_device(head, method, monkeypatch, one_torch_thread):
    from conftest import upstream_repo
    from stomax import compat

    repo = upstream_repo("unigem")
    model = _edm_like(repo, "unigem", bfn_schedule=1, atom_type_pred=head, property_pred=head)
    # UniGEM's gaussian_basis builds its centers on the hard-coded cuda:0 at every call; on the
    # simulated machine that device is meta (stomax's shim would put it on the CPU)
    monkeypatch.setattr(compat, "_linspace_on_cpu", lambda original: (
        lambda *a, **k: original(*a, **{**k, "device": META} if "device" in k else k)))
    B, N = 2, 5
    for rng in ("global", "per_molecule"):
        def run(n):
            node_mask = torch.ones(B, N, 1, device=META)
            edge_mask = torch.ones(B * N * N, 1, device=META)
            with stomax.use(model, "stomax", rng=rng), torch.no_grad():
                getattr(model, method)(B, N, node_mask, edge_mask, None, sample_steps=n)
        _assert_zero_per_step(_stomax_reads(run), per_chain_max=10)  # sigma1 values, the mask, the flag, the collapse check


# ------------------------------------------------------------------------ choosing it

def test_device_option_is_one_line_without_cuda(tmp_path):
    from click.testing import CliRunner

    from stomax.bench.cli import bench_command
    from stomax.device import DeviceError, resolve_device

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA: the refusal cannot be shown")
    assert resolve_device("auto") == torch.device("cpu")
    with pytest.raises(DeviceError, match="sees no CUDA device.*--device cpu"):
        resolve_device("cuda")
    with pytest.raises(DeviceError, match="not a device"):
        resolve_device("gpu0")
    res = CliRunner().invoke(bench_command, ["--device", "cuda", "--n-samples", "1", "--out", str(tmp_path / "o")])
    assert res.exit_code != 0 and "Traceback" not in res.output
    assert "--device cuda: torch" in res.output and not (tmp_path / "o").exists()


def test_check_every_is_checked_and_a_diverged_chain_names_its_first_bad_step(linear):
    """The finiteness flag is read every ``check_every`` steps: a chain that goes non-finite at
    step 3 of 8 stops at the next read and names step 3 and its model time."""
    from stomax.errors import NonFiniteError, SamplerValueError

    for bad in (0, -1, 2.5, True):
        with pytest.raises(SamplerValueError, match="check_every"):
            loop.ChainState(check_every=bad)
    calls = []

    class Breaks(_LinearAdapter):
        name = "breaks-device-test"

        def predict_eps(self, model, x_t, t, context):
            calls.append(t)
            eps = super().predict_eps(model, x_t, t, context)
            return eps * float("nan") if len(calls) >= 3 else eps

    adapter = Breaks()
    plugins.register(adapter, name=adapter.name)
    try:
        chain = loop.Chain(linear, stomax.sampler("ddim"), noise=lambda like: torch.zeros_like(like))
        state = loop.ChainState(check_every=4)
        with pytest.raises(NonFiniteError, match=r"first at step 3\) at model time t=0\.75"):
            loop.sample(chain, torch.ones(2, 3, 3), [k / 8 for k in range(8, -1, -1)], state=state)
        assert len(calls) == 4  # stopped at the read after step 4, not at the end of the chain
    finally:
        plugins.unregister(adapter)
