"""Hardening of the sampler step, of ``stomax.use`` across threads and of adapter options: every
bad input is one clear error naming the argument, never a NaN sample or a late failure."""
from __future__ import annotations

import threading

import numpy as np
import pytest
import torch
from click.testing import CliRunner

import stomax
from stomax import checkout, loop, plugins
from stomax.cli import cli
from stomax.errors import AdapterError, NonFiniteError, SamplerValueError, StomaxError

X = torch.randn(2, 5, 3)
E = torch.randn(2, 5, 3)
Z = torch.randn(2, 5, 3)
OK = (0.6, 0.8, 0.8, 0.6)  # mu_t, sigma_t, mu_s, sigma_s: SNR 0.75 -> 1.33


# ----------------------------------------------------------------- class 2: step()

@pytest.mark.parametrize("name", ["stomax", "ddim", "markov", "default"])
def test_reversed_step_is_refused_for_every_mean(name):
    with pytest.raises(SamplerValueError, match="reversed"):
        stomax.sampler(name).step(X, E, 0.8, 0.6, 0.6, 0.8, Z)


@pytest.mark.parametrize("name", ["stomax", "ddim"])
def test_zero_length_step_is_refused(name):
    with pytest.raises(SamplerValueError, match="zero length"):
        stomax.sampler(name).step(X, E, 0.6, 0.8, 0.6, 0.8, Z)
    with pytest.raises(SamplerValueError, match="zero length"):  # the same model time twice
        stomax.sampler(name).step(X, E, 0.6, 0.8, 0.6, 0.8, Z, t=0.5, s=0.5)


def test_mu_t_zero_needs_x0_hat():
    with pytest.raises(SamplerValueError, match="mu_t = 0"):
        stomax.sampler("stomax").step(X, E, 0.0, 1.0, 0.5, 0.5, Z)
    out = stomax.sampler("stomax").step(X, E, 0.0, 1.0, 0.5, 0.5, Z, x0_hat=X)  # BFN-style: fine
    assert torch.isfinite(out).all()


@pytest.mark.parametrize("i,value", [(0, float("nan")), (1, float("inf")), (2, float("nan")), (3, -float("inf"))])
def test_non_finite_schedule_values(i, value):
    c = list(OK)
    c[i] = value
    names = ("mu_t", "sigma_t", "mu_s", "sigma_s")
    with pytest.raises(SamplerValueError, match=f"{names[i]} is not finite"):
        stomax.sampler("stomax").step(X, E, *c, Z)


def test_negative_schedule_value():
    with pytest.raises(SamplerValueError, match="sigma_s is negative"):
        stomax.sampler("markov").step(X, E, 0.6, 0.8, 0.8, -0.6, Z)


@pytest.mark.parametrize("which", ["x_t", "eps_hat", "noise"])
def test_nan_in_tensors_names_the_tensor(which):
    args = {"x_t": X.clone(), "eps_hat": E.clone(), "noise": Z.clone()}
    args[which][1, 2, 0] = float("nan")
    with pytest.raises(NonFiniteError, match=which):
        stomax.sampler("stomax").step(args["x_t"], args["eps_hat"], *OK, args["noise"])


def test_float16_overflow_is_an_error_not_inf():
    x = torch.full((1, 4, 3), 6e4, dtype=torch.float16)
    with pytest.raises(NonFiniteError, match="overflow"):
        stomax.sampler("stomax").step(x, torch.zeros_like(x), 0.01, 0.9999, 0.02, 0.9998, None)


def test_huge_eps_overflow_is_an_error():
    e = torch.full((1, 4, 3), 3e38)
    with pytest.raises(NonFiniteError, match="non-finite x_s"):
        stomax.sampler("stomax").step(torch.zeros(1, 4, 3), e, 0.1, 0.99, 0.2, 0.97, None)


@pytest.mark.parametrize("bad", [torch.randn(1), torch.randn(2, 5, 1), torch.randn(5, 3)])
def test_noise_of_another_shape_is_not_broadcast(bad):
    with pytest.raises(SamplerValueError, match="noise has shape"):
        stomax.sampler("stomax").step(X, E, *OK, bad)


def test_eps_of_another_shape():
    with pytest.raises(SamplerValueError, match="eps_hat has shape"):
        stomax.sampler("ddim").step(X, E[:1], *OK)


def test_numpy_input_is_named():
    with pytest.raises(SamplerValueError, match="x_t must be a torch tensor.*as_tensor"):
        stomax.sampler("stomax").step(X.numpy(), E, *OK, Z)


@pytest.mark.parametrize("value,match", [("0.8", "mu_s must be a number"), (True, "mu_s must be a number"),
                                         (torch.tensor(0.8 + 0j), "mu_s must be a real"),
                                         (np.array([0.8]), "mu_s must be a number.*numpy")])
def test_bad_coefficient_types(value, match):
    with pytest.raises(SamplerValueError, match=match):
        stomax.sampler("stomax").step(X, E, 0.6, 0.8, value, 0.6, Z)


def test_integer_tensor_is_refused():
    with pytest.raises(SamplerValueError, match="floating-point"):
        stomax.sampler("ddim").step(torch.ones(2, 3, dtype=torch.long), E[0, :2], *OK)


@pytest.mark.parametrize("kw,match", [({"seed": "abc"}, "seed must be an integer"),
                                      ({"seed": 1.5}, "seed must be an integer"),
                                      ({"rng": "bogus"}, "rng must be one of")])
def test_bad_noise_arguments_of_use(kw, match):
    from stomax_adapters.embedded import ADAPTER

    with pytest.raises(SamplerValueError, match=match):
        with stomax.use(ADAPTER.default_target(), "stomax", **kw):
            pass


def test_sampler_name_must_be_a_string():
    with pytest.raises(StomaxError, match="must be a string"):
        stomax.sampler(3)


class _NaNModel:
    """A 'network' that breaks: its eps is NaN."""


def test_broken_network_in_the_loop_is_an_error():
    from stomax.adapter import Adapter

    class NaNAdapter(Adapter):
        name = "nan-test"

        def claims(self, target):
            return isinstance(target, _NaNModel)

        def predict_eps(self, model, x_t, t, context):
            return torch.full_like(x_t, float("nan"))

        def schedule(self, model, t):
            return (1.0 - t, t ** 0.5) if t else (1.0, 0.0)

    adapter = NaNAdapter()
    plugins.register(adapter, name="nan-test")
    try:
        chain = loop.Chain(_NaNModel(), stomax.sampler("stomax"), noise=torch.randn_like)
        with pytest.raises(NonFiniteError, match="eps_hat contains a non-finite value.*network output"):
            loop.sample(chain, torch.randn(1, 3, 3), [0.9, 0.5, 0.0])
    finally:
        plugins.unregister(adapter)


# ------------------------------------------------------------ class 3: use() and threads

class Model:
    def step_method(self, x):
        return ("native", x)


def _fake_adapter():
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    try:
        import _fake_adapter
    finally:
        sys.path.pop(0)
    return _fake_adapter


@pytest.fixture
def fake():
    mod = _fake_adapter()
    ns = {}
    exec(mod.FAKE_MODULE_SOURCE, ns)
    plugins.register(mod.ADAPTER, name="fake-threads")
    yield ns["FakeDiffusion"]
    plugins.unregister(mod.ADAPTER)


def test_two_threads_two_samplers_on_one_model(fake):
    model = fake()
    barrier = threading.Barrier(2)
    seen = {}

    def worker(name):
        with stomax.use(model, name):
            barrier.wait()  # both blocks are open at once
            seen[name] = [model.step_method(i)[0] for i in range(5)]
            barrier.wait()

    threads = [threading.Thread(target=worker, args=(n,)) for n in ("stomax", "ddim")]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert seen == {"stomax": ["stomax"] * 5, "ddim": ["ddim"] * 5}
    assert model.step_method(0)[0] == "native" and "step_method" not in vars(model)


def test_a_thread_outside_any_block_runs_native(fake):
    model = fake()
    inside, result = threading.Event(), {}

    def other():
        inside.wait()
        result["other"] = model.step_method(1)[0]

    t = threading.Thread(target=other)
    t.start()
    with stomax.use(model, "stomax"):
        inside.set()
        t.join()
        assert model.step_method(1)[0] == "stomax"
    assert result["other"] == "native"


def test_class_block_nested_in_instance_block_takes_effect(fake):
    model = fake()
    with stomax.use(model, "stomax"):
        assert model.step_method(0)[0] == "stomax"
        with stomax.use(fake, "ddim"):
            assert model.step_method(0)[0] == "ddim"  # the innermost block wins
            assert fake().step_method(0)[0] == "ddim"
        assert model.step_method(0)[0] == "stomax"
        assert fake().step_method(0)[0] == "native"
    assert model.step_method(0)[0] == "native" and "step_method" not in vars(model)


def test_instance_block_nested_in_class_block(fake):
    before = vars(fake).get("step_method")
    model, other = fake(), fake()
    with stomax.use(fake, "ddim"):
        with stomax.use(model, "interp", p_prime=0.5):
            assert model.step_method(0)[0] == "interp(p_prime=0.5)"
            assert other.step_method(0)[0] == "ddim"
        assert model.step_method(0)[0] == "ddim"
    assert vars(fake).get("step_method") is before and "step_method" not in vars(model)


# ----------------------------------------------------------------- class 6: late errors

@pytest.mark.parametrize("value,match", [("abc", "n_steps must be a whole number"), ("0", "n_steps must be"),
                                         ("2.5", "n_steps must be")])
def test_patch_refuses_bad_n_steps_before_touching_anything(tmp_path, value, match):
    r = CliRunner().invoke(cli, ["patch", "--repo", "edm", "--path", str(tmp_path), "--sampler", "stomax",
                                 "--param", f"n_steps={value}"])
    assert r.exit_code != 0 and "Traceback" not in r.output
    assert "n_steps" in r.output, r.output
    assert list(tmp_path.iterdir()) == []


def test_make_config_checks_option_values():
    with pytest.raises(SamplerValueError, match="n_steps"):
        checkout.make_config("edm", "stomax", {"n_steps": -3})
    with pytest.raises(SamplerValueError, match="first_step"):
        checkout.make_config("geobfn", "stomax", {"first_step": "sometimes"})
    with pytest.raises(SamplerValueError, match="bfn_flavour"):
        checkout.make_config("unigem", "stomax", {"bfn_flavour": "fast"})
    assert checkout.make_config("edm", "stomax", {"n_steps": 50})["options"] == {"n_steps": 50}


def test_use_refuses_unknown_and_bad_options(fake):
    model = fake()
    with pytest.raises(AdapterError, match="no option bogus"):
        with stomax.use(model, "stomax", options={"bogus": 1}):
            pass
    from stomax_adapters.edm import ADAPTER

    with pytest.raises(SamplerValueError, match="n_steps"):
        ADAPTER.check_options({"n_steps": "abc"})
    assert "step_method" not in vars(model)


def test_nested_blocks_on_class_and_instance_run_the_body_once():
    """An instance patch whose native is the class's patch must not run the class body again:
    the innermost block alone decides (and its noise arguments with it)."""
    from stomax.adapter import Adapter, PatchPoint

    calls = []

    class Toy:
        def sample(self):
            return "native"

    class NestAdapter(Adapter):
        name = "nest-test"

        def claims(self, target):
            cls = target if isinstance(target, type) else type(target)
            return issubclass(cls, Toy)

        def patch_points(self, target):
            def build(native, active):
                def sample(self):
                    calls.append((active().sampler.label(), active().seed))
                    return native(self)
                return sample
            return [PatchPoint(target, "sample", build)]

    adapter = NestAdapter()
    plugins.register(adapter, name="nest-test")
    try:
        m = Toy()
        with stomax.use(Toy, "ddim", seed=1):
            with stomax.use(m, "stomax", seed=2):
                assert m.sample() == "native"
            assert m.sample() == "native"
        assert m.sample() == "native"
    finally:
        plugins.unregister(adapter)
    assert calls == [("stomax", 2), ("ddim", 1)]
    assert "sample" not in vars(m) and Toy.__dict__["sample"].__name__ == "sample"


def test_a_process_wide_block_holds_in_every_thread(fake):
    """What a patched upstream process enters (`stomax patch` / `stomax run`): every thread samples
    with the configured rule, not only the one that imported the module."""
    from stomax.patching import use

    model, seen = fake(), {}
    with use(model, "stomax", all_threads=True):
        t = threading.Thread(target=lambda: seen.setdefault("other", model.step_method(0)[0]))
        t.start()
        t.join()
        assert model.step_method(0)[0] == "stomax"
    assert seen["other"] == "stomax" and model.step_method(0)[0] == "native"
