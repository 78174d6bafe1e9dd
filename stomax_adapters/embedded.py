"""Adapter for stomax's embedded default model (a small EGNN diffusion model trained by stomax
on QM9, EDM parameterisation; weights shipped in ``stomax/embedded/weights``).

* ``predict_eps``: ``x_t`` (B, N, 9) = [positions, one-hot / 4, charge / 10] at ``t`` in [0, 1],
  ``context["node_mask"]`` (B, N) optional.
* ``schedule``: ``(mu_t, sigma_t)`` of the polynomial_2 table at ``round(t T)`` (t off the 1/T
  lattice is refused rather than silently rounded).

``stomax.use(model, "stomax")`` patches ``model.sample`` (the model's own entry point).
"""
from __future__ import annotations

import torch

from stomax.adapter import Adapter, LoadedModel, PatchPoint
from stomax.embedded.loader import EmbeddedModel, load_embedded
from stomax.errors import PatchError

__all__ = ["EmbeddedAdapter", "ADAPTER", "load_embedded"]


class EmbeddedAdapter(Adapter):
    name = "embedded"
    summary = "stomax's own small EGNN diffusion model trained on QM9 (EDM parameterisation), shipped in the package"
    patch_class = "EmbeddedModel"

    def claims(self, target) -> bool:
        cls = target if isinstance(target, type) else type(target)
        return isinstance(cls, type) and issubclass(cls, EmbeddedModel)

    def default_target(self):
        return EmbeddedModel

    # ------------------------------------------------------------------------ hooks
    def predict_eps(self, model, x_t, t, context):
        with torch.no_grad():
            return model.predict_eps(x_t, t, (context or {}).get("node_mask"))

    def schedule(self, model, t):
        if isinstance(t, (int, float)):
            mu, sigma = model.schedule.at(int(model.schedule.index(t)), torch.float64)
            return float(mu), float(sigma)
        mu, sigma = model.schedule(t)
        return (mu.view(-1, 1, 1), sigma.view(-1, 1, 1)) if mu.dim() == 1 else (mu, sigma)

    # ---------------------------------------------------------------------- patching
    def patch_points(self, target):
        def build(native, active):
            def sample(self, n_samples, sampler=None, **kwargs):
                return native(self, n_samples, active().sampler if sampler is None else sampler, **kwargs)
            return sample
        return [PatchPoint(target, "sample", build)]

    def verify_checkout(self, path):
        raise PatchError("the embedded model is part of stomax: there is no checkout to patch; "
                         "use `stomax.use(model, ...)` or `stomax bench`")

    # ------------------------------------------------------------------ benchmarking
    def load_model(self, model_path=None, checkout=None, device: str = "cpu") -> LoadedModel:
        module = load_embedded(device=device, path=model_path)
        info = module.info
        return LoadedModel(self, module, dataset="qm9", describe={
            "dataset": "qm9", "model": "embedded/qm9_small",
            "checkpoint_sha256": info.get("checkpoint_sha256"), "n_params": info.get("n_params"),
            "train_steps": info.get("steps"), "upstream_commit": None})

    def sample_molecules(self, model, n_samples, sampler, *, n_steps=None, seed=0, first_index=0,
                         batch_size=100, progress=None, rng="per_molecule", spacing="auto"):
        from stomax.embedded.sample import sample
        return sample(self.module_of(model), n_samples, sampler, n_steps=n_steps, seed=seed,
                      first_index=first_index, batch_size=batch_size, progress=progress, spacing=spacing)


ADAPTER = EmbeddedAdapter()
