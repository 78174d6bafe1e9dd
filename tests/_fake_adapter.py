"""A tiny stand-in codebase and its adapter, to test patching without any upstream checkout."""
from __future__ import annotations

import textwrap

from stomax.adapter import Adapter, PatchPoint
from stomax.hookspecs import hookimpl

FAKE_MODULE_SOURCE = textwrap.dedent('''\
    class FakeDiffusion:
        """A 'model' whose per-step method says which rule ran."""

        def step_method(self, x):
            return ("native", x)

        def sample(self, n):
            return [self.step_method(i) for i in range(n)]
''')


class FakeAdapter(Adapter):
    name = "fake"
    summary = "test adapter"
    module = "fakerepo.model"
    module_file = "fakerepo/model.py"
    patch_class = "FakeDiffusion"
    patch_markers = ("def step_method",)
    checkout_markers = ("fakerepo/model.py", "fakerepo/__init__.py")
    options = {"n_steps": "number of steps"}

    def claims(self, target):
        cls = target if isinstance(target, type) else type(target)
        return cls.__name__ == "FakeDiffusion"

    def runtime(self):
        import contextlib
        import sys

        @contextlib.contextmanager
        def shims():
            sys.stderr.write("fake runtime on\n")
            yield
            sys.stderr.write("fake runtime off\n")
        return shims()

    def patch_points(self, target):
        def build(native, active):
            def step_method(self, x):
                a = active()
                return (a.sampler.label(), x, dict(a.options))
            return step_method
        return [PatchPoint(target, "step_method", build)]


ADAPTER = FakeAdapter()


class Plugin:
    @hookimpl
    def stomax_adapters(self):
        return [ADAPTER]


@hookimpl
def stomax_adapters():
    """Module-level hook, so ``STOMAX_PLUGINS=_fake_adapter`` loads this adapter in a subprocess."""
    return [ADAPTER]
