"""Adapter plugin for stomax's embedded default model (a small EGNN diffusion model trained by
stomax on QM9, EDM parameterisation; weights shipped in ``stomax/embedded/weights``).

It answers the same hooks as any upstream adapter:

* ``predict_eps(model, x_t, t, context)``: ``x_t`` (B, N, 9) = [positions, one-hot / 4,
  charge / 10], ``t`` in [0, 1] (float or (B,)), ``context["node_mask"]`` (B, N) optional.
* ``schedule(model, t)``: ``(mu_t, sigma_t)`` of the polynomial_2 table at ``round(t T)``
  (t off the 1/T lattice is refused rather than silently rounded).

``stomax.use(model, "stomax")`` patches ``model.sample`` (the model's own sampling entry point).
"""
from __future__ import annotations

import torch

from stomax.adapter import Adapter, PatchPoint
from stomax.hookspecs import hookimpl
from stomax.embedded.loader import EmbeddedModel, load_embedded  # noqa: F401 (re-export)

__all__ = ["EmbeddedAdapter", "ADAPTER", "load_embedded"]


class EmbeddedAdapter(Adapter):
    name = "embedded"
    summary = "stomax's own small EGNN diffusion model trained on QM9 (EDM parameterisation), shipped in the package"
    module = "stomax.embedded.loader"
    module_file = "stomax/embedded/loader.py"
    patch_class = "EmbeddedModel"

    def claims(self, target) -> bool:
        cls = target if isinstance(target, type) else type(target)
        return isinstance(cls, type) and issubclass(cls, EmbeddedModel)

    def default_target(self):
        return EmbeddedModel

    def patch_points(self, target):
        def build(native, active):
            def sample(self, n_samples, sampler=None, **kwargs):
                return native(self, n_samples, active().sampler if sampler is None else sampler, **kwargs)
            return sample
        return [PatchPoint(target, "sample", build)]

    def verify_checkout(self, path):
        from stomax.errors import PatchError
        raise PatchError("the embedded model is part of stomax: there is no checkout to patch; "
                         "use `stomax.use(model, ...)` or `stomax bench`")

    # ----------------------------------------------------------------- bench hooks
    def load_model(self, model_path=None, checkout=None, device: str = "cpu"):
        return load_embedded(device=device, path=model_path)

    def sample_molecules(self, model, n_samples, sampler, *, n_steps=None, seed=0, first_index=0,
                         batch_size=100, progress=None):
        from stomax.embedded.sample import sample
        return sample(model, n_samples, sampler, n_steps=n_steps, seed=seed,
                      first_index=first_index, batch_size=batch_size, progress=progress)

    def describe_model(self, model):
        info = dict(getattr(model, "info", {}) or {})
        return {"dataset": "qm9", "model": "embedded/qm9_small",
                "checkpoint_sha256": info.get("checkpoint_sha256"),
                "n_params": info.get("n_params"), "train_steps": info.get("steps"),
                "upstream_commit": None}


ADAPTER = EmbeddedAdapter()


@hookimpl
def stomax_adapters():
    return [ADAPTER]


@hookimpl
def predict_eps(model, x_t, t, context):
    if not isinstance(model, EmbeddedModel):
        return None
    node_mask = (context or {}).get("node_mask")
    with torch.no_grad():
        return model.predict_eps(x_t, t, node_mask)


@hookimpl
def schedule(model, t):
    if not isinstance(model, EmbeddedModel):
        return None
    mu, sigma = model.schedule(t)
    if mu.dim() == 1:  # one time per molecule: broadcast against (B, N, D)
        mu, sigma = mu.view(-1, 1, 1), sigma.view(-1, 1, 1)
    return mu, sigma
