"""The base class every adapter (one per upstream codebase) derives from.

An adapter maps one upstream codebase, and nothing else:

1. it recognises its models and checkouts (:meth:`Adapter.claims`, :meth:`verify_checkout`,
   :attr:`module`, :attr:`module_file`, :attr:`patch_class`);
2. it implements the two model hooks, :meth:`predict_eps` (network call + output conversion)
   and :meth:`schedule`, as plain methods -- the plugin manager calls them for the models the
   adapter claims (:class:`stomax.plugins.AdapterPlugin`);
3. it names its patch points (:meth:`patch_points`, used by :func:`stomax.use` and ``stomax
   patch``), whose replacements run the step through :func:`stomax.loop.step`;
4. it loads a trained model into a typed :class:`LoadedModel` and samples it
   (:meth:`load_model`, :meth:`sample_molecules`) for ``stomax bench``.

A new model family is a separate package with an ``Adapter`` subclass registered under the
entry-point group ``stomax.adapters`` (see the README, "Writing an adapter").
"""
from __future__ import annotations

import contextlib
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

from .errors import AdapterError, NotSupportedError, PatchError

_RUNTIME_LOCK = threading.RLock()
_RUNTIMES: dict[str, list] = {}  # adapter name -> [depth, the entered runtime's exit stack]


@dataclass
class LoadedModel:
    """A trained model as :meth:`Adapter.load_model` returns it: ``module`` is the upstream model
    object the hooks take; ``describe`` what a benchmark manifest records (checkpoint sha256,
    upstream commit, dataset, ...).  Adapters subclass it for what else they need."""

    adapter: "Adapter"
    module: Any
    dataset: str = "qm9"
    describe: dict = field(default_factory=dict)


@dataclass
class PatchPoint:
    """Replace ``owner.<attribute>`` while a sampler is active.

    ``build(native, active)`` returns the replacement, a function ``(self, *args, **kwargs)``;
    ``native`` is the original callable with the same signature and ``active()`` returns the
    :class:`stomax.patching.ActivePatch` in force (sampler, counters) at call time.
    """

    owner: Any
    attribute: str
    build: Callable[[Callable, Callable[[], Any]], Callable]


class Adapter:
    """Subclass per upstream codebase.  Keep the module importable without the upstream code."""

    #: short name used on the command line (``--repo NAME``) and in ``stomax adapters``
    name: str = ""
    summary: str = ""
    #: network calls a chain makes outside its steps (the final decode: EDM's t = 0 call, a
    #: BFN's final t = 1 call), counted in a chain's NFE
    final_calls: int = 1
    #: dotted module, relative to the checkout root, holding the class to patch
    module: str = ""
    #: that module's file, relative to the checkout root
    module_file: str = ""
    #: name of the class in ``module`` whose methods are patched
    patch_class: str = ""
    #: source snippets that must be present in ``module_file`` for the patch to be valid
    patch_markers: tuple[str, ...] = ()
    #: relative paths that together identify a checkout of this codebase
    checkout_markers: tuple[str, ...] = ()
    #: adapter options accepted in ``use(..., options={...})`` and ``--param``: name -> description
    options: dict = {}
    #: ``(option, file)`` pairs: a patched upstream run given ``option DIR`` writes its log to
    #: ``DIR/file``; stomax appends to it which sampler produced the run
    run_logs: tuple = ()

    # ---------------------------------------------------------------- the model hooks
    def predict_eps(self, model, x_t, t, context):
        """``eps_hat`` (tensor like ``x_t``) or a :class:`stomax.loop.Prediction` (x0 models)."""
        raise NotSupportedError(f"adapter {self.name!r} does not implement predict_eps")

    def schedule(self, model, t):
        """``(mu_t, sigma_t)`` of ``model``'s noise schedule at model time ``t``."""
        raise NotSupportedError(f"adapter {self.name!r} does not implement schedule")

    def check_options(self, options: dict) -> dict:
        """Refuse unknown adapter options (one clear error naming them); returns ``options``."""
        unknown = sorted(set(options) - set(self.options or {}))
        if unknown:
            known = ", ".join(sorted(self.options or {})) or "none"
            raise AdapterError(f"adapter {self.name!r} has no option {', '.join(unknown)}; its options: {known}")
        return options

    # -------------------------------------------------------------- in-memory patching
    def claims(self, target) -> bool:
        """True if ``target`` (instance or class) is a model of this codebase."""
        cls = target if isinstance(target, type) else type(target)
        return any(c.__name__ == self.patch_class and c.__module__.endswith(self.module.rsplit(".", 1)[-1])
                   for c in cls.__mro__)

    def patch_points(self, target) -> list[PatchPoint]:  # pragma: no cover - abstract
        raise NotSupportedError(f"adapter {self.name!r} does not list its patch points")

    def default_target(self):
        """What ``stomax.use("<name>", ...)`` patches: the upstream class, imported from
        ``sys.modules`` (the user's script has imported it)."""
        import sys

        for modname, mod in list(sys.modules.items()):
            if modname == self.module or modname.endswith("." + self.module):
                cls = getattr(mod, self.patch_class, None)
                if cls is not None:
                    return cls
        raise PatchError(f"adapter {self.name!r}: module {self.module!r} is not imported yet; "
                         f"import it first or pass the {self.patch_class} class or instance")

    # ---------------------------------------------------------------- on-disk patching
    def verify_checkout(self, path: Path) -> Path:
        """Check ``path`` is a checkout of this codebase with the patch point intact."""
        path = Path(path).expanduser().resolve()
        if not path.is_dir():
            raise PatchError(f"{path} is not a directory")
        missing = [m for m in self.checkout_markers if not (path / m).exists()]
        if missing:
            raise PatchError(f"{path} does not look like a checkout of {self.name} (missing {', '.join(missing)}); "
                             "pass its repository root (--path for stomax patch, --checkout for stomax bench)")
        src = (path / self.module_file).read_text(encoding="utf-8", errors="replace")
        gone = [m for m in self.patch_markers if m not in src]
        if gone:
            raise PatchError(f"{path / self.module_file} no longer contains {gone!r}: the upstream "
                             f"code changed and the {self.name} adapter cannot patch it safely")
        return path

    # ------------------------------------------------------------ benchmarking (bench)
    def load_model(self, model_path=None, checkout=None, device: str = "cpu") -> LoadedModel:
        """Load a trained model: ``model_path`` is the upstream output/model directory (or the
        embedded weights when None), ``checkout`` the upstream repository root."""
        raise NotSupportedError(f"adapter {self.name!r} cannot load models for `stomax bench`")

    def sample_molecules(self, model: LoadedModel, n_samples: int, sampler, *, n_steps: int | None = None,
                         seed: int = 0, first_index: int = 0, batch_size: int = 100,
                         progress=None, rng: str = "per_molecule") -> dict:
        """Sample ``n_samples`` molecules with ``sampler``; molecule ``i`` of the call is global
        molecule ``first_index + i``.  ``rng="per_molecule"``: every molecule draws from its
        own generator seeded from ``(seed, first_index + i)``; ``"global"``: the global torch
        RNG seeded with ``seed``, in the upstream order.  Returns numpy arrays ``positions``
        (M, N, 3) float32 Angstrom, ``atom_types`` (M, N) int64 (indices into the dataset's atom
        decoder), ``node_mask`` (M, N) bool, optionally ``charges``.  ``progress(k)`` is called
        with the number of molecules finished, when given."""
        raise NotSupportedError(f"adapter {self.name!r} cannot sample for `stomax bench`")

    def describe_model(self, model: LoadedModel) -> dict:
        """What a benchmark manifest records about ``model``: e.g. ``checkpoint_sha256``,
        ``upstream_commit``, ``dataset`` ("qm9" or "geom")."""
        return dict(self.loaded(model).describe)

    def loaded(self, model) -> LoadedModel:
        """``model`` as this adapter's :class:`LoadedModel`, or one clear error."""
        if not isinstance(model, LoadedModel) or model.adapter is not self:
            raise AdapterError(f"adapter {self.name!r}: load the model with its load_model() first "
                               f"(got {type(model).__name__})")
        return model

    def module_of(self, model):
        """The upstream model object inside a :class:`LoadedModel`."""
        return self.loaded(model).module

    def runtime(self):
        """A context manager for the compatibility shims the upstream code needs (CPU stand-ins
        for hard-coded ``cuda``, missing compiled dependencies, ``torch.load`` defaults, ...):
        installed on entry, restored on exit.  :func:`stomax.use`, ``load_model`` and
        ``sample_molecules`` run inside it; a patched upstream process for its whole life.
        Default: nothing."""
        return contextlib.nullcontext()

    @contextlib.contextmanager
    def shims(self) -> Iterator[None]:
        """:meth:`runtime`, entered once however deeply the blocks that need it nest (a
        patched process, a ``use`` block, ``load_model``); left when the outermost ends."""
        with _RUNTIME_LOCK:
            entry = _RUNTIMES.setdefault(self.name, [0, None])
            if entry[0] == 0:
                stack = contextlib.ExitStack()
                stack.enter_context(self.runtime())
                entry[1] = stack
            entry[0] += 1
        try:
            yield
        finally:
            with _RUNTIME_LOCK:
                entry[0] -= 1
                if entry[0] == 0:
                    stack, entry[1] = entry[1], None
                    stack.close()

    def __repr__(self) -> str:
        return f"<stomax adapter {self.name}>"
