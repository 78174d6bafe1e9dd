"""stomax.use: patch and restore exactly, on exit, on exceptions, nested, instance vs class."""
import pytest

import stomax
from stomax import plugins
from stomax.errors import AdapterError

from _fake_adapter import FAKE_MODULE_SOURCE, Plugin


@pytest.fixture
def fake():
    ns = {}
    exec(compile(FAKE_MODULE_SOURCE, "fakerepo/model.py", "exec"), ns)
    plugin = Plugin()
    plugins.register(plugin, name="fake-test")
    yield ns["FakeDiffusion"]
    plugins.unregister(plugin)


def test_class_patch_and_exact_restore(fake):
    original = fake.__dict__["step_method"]
    m = fake()
    assert m.step_method(1) == ("native", 1)
    with stomax.use(fake, "stomax"):
        assert m.step_method(1)[0] == "stomax"
        assert fake().sample(2)[1][0] == "stomax"
    assert fake.__dict__["step_method"] is original
    assert m.step_method(1) == ("native", 1)


def test_instance_patch_leaves_class_and_other_instances(fake):
    a, b = fake(), fake()
    with stomax.use(a, "ddim"):
        assert a.step_method(0)[0] == "ddim"
        assert b.step_method(0)[0] == "native"
    assert "step_method" not in a.__dict__
    assert a.step_method(0)[0] == "native"


def test_restored_on_exception(fake):
    original = fake.__dict__["step_method"]
    with pytest.raises(RuntimeError, match="boom"):
        with stomax.use(fake, "stomax"):
            raise RuntimeError("boom")
    assert fake.__dict__["step_method"] is original


def test_nesting_inner_wins_then_outer_restored(fake):
    original = fake.__dict__["step_method"]
    m = fake()
    with stomax.use(fake, "stomax"):
        wrapper = fake.__dict__["step_method"]
        with stomax.use(fake, "interp", p_prime=0.5):
            assert m.step_method(0)[0] == "interp(p_prime=0.5)"
            assert fake.__dict__["step_method"] is wrapper  # not wrapped twice
        assert m.step_method(0)[0] == "stomax"
    assert fake.__dict__["step_method"] is original


def test_sampler_object_and_options(fake):
    s = stomax.sampler("markov", var="posterior")
    with stomax.use(fake, s, options={"n_steps": 10}):
        label, _, opts = fake().step_method(0)
    assert label == "markov(var=posterior)" and opts == {"n_steps": 10}


def test_use_by_adapter_name_needs_import(fake):
    with pytest.raises(stomax.PatchError, match="not imported"):
        with stomax.use("fake", "stomax"):
            pass


def test_bad_sampler_patches_nothing(fake):
    original = fake.__dict__["step_method"]
    with pytest.raises(stomax.UnknownSamplerError):
        with stomax.use(fake, "nope"):
            pass
    assert fake.__dict__["step_method"] is original


def test_unknown_target():
    class Other:
        pass

    with pytest.raises(AdapterError, match="Other"):
        with stomax.use(Other(), "stomax"):
            pass


def test_use_accepts_what_load_model_returns():
    """`stomax.use(model, ...)` on an adapter's LoadedModel patches its upstream module."""
    import numpy as np

    import stomax
    from stomax.embedded.sample import sample
    from stomax_adapters.embedded import ADAPTER

    model = ADAPTER.load_model()
    with stomax.use(model, "interp", p_prime=0.5):
        got = model.module.sample(3, n_steps=4, seed=1)
    want = sample(model.module, 3, stomax.sampler("interp", p_prime=0.5), n_steps=4, seed=1)
    native = model.module.sample(3, n_steps=4, seed=1)
    assert np.array_equal(got["positions"], want["positions"])
    assert not np.array_equal(native["positions"], want["positions"])
