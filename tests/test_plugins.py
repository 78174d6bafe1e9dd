"""The plugin manager: built-ins come through the entry-point group, third parties plug in the same way."""
from importlib import metadata

import torch
from click.testing import CliRunner

import stomax
from stomax import plugins
from stomax.cli import cli
from stomax.loop import StepState
from stomax.hookspecs import hookimpl
from stomax.samplers import Coefficients, Sampler, SamplerSpec, StepOutput


def test_builtins_are_registered_through_the_entry_point_group():
    eps = {ep.name: ep.value for ep in metadata.entry_points(group="stomax.samplers")}
    assert eps.get("samplers") == "stomax.builtin"
    pm = plugins.get_plugin_manager()
    import stomax.builtin

    assert pm.get_plugin("samplers") is stomax.builtin
    assert {"default", "markov", "ddim", "stomax", "interp"} <= set(plugins.sampler_specs())


class HalfwayPlugin:
    """A third-party sampler: its own name, parameters and its own step rule."""

    @hookimpl
    def stomax_samplers(self):
        return [SamplerSpec("halfway", "x_s = x_t / 2 (test)", self.make, {"scale": "factor"})]

    def make(self, scale=0.5):
        from stomax import family

        return Sampler("halfway", family.gamma_stomax, mean="test", params={"scale": scale})

    @hookimpl
    def step(self, state, eps_hat, coeffs, noise, sampler):
        if sampler.name != "halfway":
            return None
        return StepOutput(state.x_t * sampler.params["scale"], state.x_t)


def test_third_party_sampler_plugin():
    plugin = HalfwayPlugin()
    plugins.register(plugin, name="halfway-test")
    try:
        s = stomax.sampler("halfway", scale=0.25)
        x = torch.ones(1, 3, 3)
        hook = plugins.hooks().step
        out = hook(state=StepState(x), eps_hat=torch.zeros_like(x), coeffs=Coefficients(0.5, 0.5, 0.6, 0.4),
                   noise=None, sampler=s, history=None, denoise=None)
        assert torch.equal(out.x_s, x * 0.25)  # (its 5-argument step still works: pluggy passes what it takes)
        # built-in samplers still go through the built-in step
        out = hook(state=StepState(x), eps_hat=torch.zeros_like(x), coeffs=Coefficients(0.5, 0.5, 0.6, 0.4),
                   noise=None, sampler=stomax.sampler("ddim"), history=None, denoise=None)
        assert torch.allclose(out.x_s, x * 0.6 / 0.5)
        r = CliRunner().invoke(cli, ["samplers"])
        assert "halfway" in r.output and "scale: factor" in r.output
    finally:
        plugins.unregister(plugin)
    assert "halfway" not in plugins.sampler_specs()


def test_cli_samplers_lists_parameters():
    r = CliRunner().invoke(cli, ["samplers", "--json"])
    assert r.exit_code == 0
    import json

    data = json.loads(r.output)
    assert "p_prime" in data["interp"]["params"] and "var" in data["stomax"]["params"]


def test_broken_plugin_does_not_break_the_rest(monkeypatch):
    monkeypatch.setenv("STOMAX_PLUGINS", "no_such_plugin_module")
    try:
        plugins.get_plugin_manager(reload=True)
        assert "no_such_plugin_module" in plugins.load_errors
        assert "stomax" in plugins.sampler_specs()
        r = CliRunner().invoke(cli, ["adapters"])
        assert "no_such_plugin_module" in r.output and "failed to load" in r.output
    finally:
        monkeypatch.delenv("STOMAX_PLUGINS")
        plugins.get_plugin_manager(reload=True)


class PlainPlugin:
    """A third-party sampler that declares no parameters (the DDIM rule under its own name)."""

    def __init__(self):
        self.built = 0

    @hookimpl
    def stomax_samplers(self):
        return [SamplerSpec("plain", "DDIM under another name (test)", self.make)]

    def make(self):
        from stomax import family

        self.built += 1
        return Sampler("plain", family.gamma_ddim, mean="ddim", var="sde")


def test_parameterless_plugin_sampler_benches_and_is_built_once_per_cell(tmp_path):
    from stomax.bench.runner import run_bench

    plugin = PlainPlugin()
    plugins.register(plugin, name="plain-test")
    try:
        run_bench(model=["embedded"], samplers="plain", steps="3", n_samples=2, shard_size=1, data_row=False,
                  out=str(tmp_path / "b"), progress=False, echo=lambda *_: None)
        import json

        rows = json.loads((tmp_path / "b" / "results.json").read_text())["rows"]
        assert [(r["sampler"], r["n"]) for r in rows] == [("plain", 2)]
        # once while planning the cell, once per shard in the worker that samples it
        print("builds:", plugin.built)
        assert plugin.built <= 1 + 2, plugin.built
    finally:
        plugins.unregister(plugin)


def test_misspelt_parameter_names_the_accepted_ones_and_the_closest():
    import pytest

    with pytest.raises(stomax.SamplerValueError, match=r"did you mean 'temperature'\?.*temperature"):
        stomax.sampler("stomax", temprature=0.8)
    r = CliRunner().invoke(cli, ["bench", "--param", "temprature=0.8", "--no-data-row", "--n-samples", "1"])
    assert r.exit_code != 0 and "Traceback" not in r.output
    assert "did you mean 'temperature'?" in r.output and "they take: allow_biased, temperature, var" in r.output
