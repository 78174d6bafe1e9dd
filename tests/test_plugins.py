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
    assert eps.get("samplers") == "stomax.samplers"
    pm = plugins.get_plugin_manager()
    assert pm.get_plugin("samplers") is stomax.samplers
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
