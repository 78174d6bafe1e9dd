"""The embedded model object and the loader for the packaged weights."""
from __future__ import annotations

import json
from importlib import resources

import torch
from torch import nn

from .layout import ATOM_DECODER, QM9_N_NODES  # noqa: F401 - part of this module's public names
from .model import EGNNDynamics, count_parameters
from .schedule import Schedule
from .._io import sha256_bytes
from ..errors import InputValueError

__all__ = ["EmbeddedModel", "load_embedded", "weights_path", "QM9_N_NODES", "ATOM_DECODER"]

WEIGHTS_NAME = "qm9_small"


class EmbeddedModel(nn.Module):
    """Network + schedule of the embedded default.  The diffused state is ``(B, N, 3 + 5 + 1)``:
    positions (zero CoM), one-hot / 4, atomic number / 10 (EDM's QM9 layout, include_charges)."""

    n_dims = 3
    num_classes = 5
    include_charges = True
    #: ``torch.bfloat16`` runs the network under CPU/CUDA autocast in that dtype (weights stay
    #: float32; ~1.4x faster sampling on CPUs with AMX / AVX512-BF16); None = float32
    autocast_dtype: torch.dtype | None = None

    def __init__(self, net: EGNNDynamics, schedule: Schedule | None = None, info: dict | None = None):
        super().__init__()
        self.net = net
        self.schedule = schedule or Schedule(1000)
        self.T = self.schedule.T
        self.info = dict(info or {})

    @property
    def device(self) -> torch.device:
        """Where the network's weights live (sampling builds its state there)."""
        return next(self.net.parameters()).device

    @property
    def n_features(self) -> int:
        return self.num_classes + int(self.include_charges)

    @property
    def state_dim(self) -> int:
        return self.n_dims + self.n_features

    def predict_eps(self, x_t: torch.Tensor, t, node_mask: torch.Tensor | None = None) -> torch.Tensor:
        """eps_hat for the state ``x_t`` (B, N, 9) at time ``t`` in [0, 1] (float or (B,)).
        ``node_mask`` (B, N) or (B, N, 1); ``None``: every atom is real (no padding), which takes
        the network's dense path without reading the mask."""
        B, N, _ = x_t.shape
        if node_mask is not None:
            node_mask = node_mask.reshape(B, N).bool()
        dt = self.autocast_dtype
        if dt is None:
            ex, eh = self.net(x_t[..., :3], x_t[..., 3:], t, node_mask)
        else:
            with torch.autocast(x_t.device.type, dtype=dt):
                ex, eh = self.net(x_t[..., :3], x_t[..., 3:], t, node_mask)
        return torch.cat([ex.to(x_t.dtype), eh.to(x_t.dtype)], dim=-1)

    def forward(self, x_t, t, node_mask=None):
        return self.predict_eps(x_t, t, node_mask)

    def sample(self, n_samples: int, sampler=None, **kwargs) -> dict:
        """Sample molecules (see :func:`stomax.embedded.sample.sample`); ``sampler=None`` is the
        native rule, or the one ``stomax.use(model, ...)`` put in force."""
        from .sample import sample as _sample
        return _sample(self, n_samples, "default" if sampler is None else sampler, **kwargs)


def weights_path(name: str = WEIGHTS_NAME, suffix: str = ".pt"):
    return resources.files("stomax.embedded").joinpath("weights", name + suffix)


def load_embedded(device: str = "cpu", path=None, autocast: str | None = None) -> EmbeddedModel:
    """The trained embedded default model from the packaged EMA weights (weights_only load).
    ``autocast="bf16"`` sets :attr:`EmbeddedModel.autocast_dtype` (bfloat16 network calls)."""
    if autocast not in (None, "fp32", "bf16"):
        raise InputValueError(f"autocast must be None, 'fp32' or 'bf16', got {autocast!r}")
    if path is None:
        wp = weights_path()
        jp = weights_path(suffix=".json")
    else:
        import pathlib
        wp = pathlib.Path(path)
        jp = wp.with_suffix(".json")
    with resources.as_file(wp) as p:
        data = p.read_bytes()
        sd = torch.load(p, map_location=device, weights_only=True)
    info = {}
    try:
        info = json.loads(jp.read_text())
    except (FileNotFoundError, OSError, ValueError):
        pass
    if "architecture" not in info and path is not None:  # a snapshot in a training run directory
        import pathlib
        cfg = pathlib.Path(path).parent / "config.json"
        if cfg.exists():
            c = json.loads(cfg.read_text())
            info = {"architecture": c["model"], "T": c["args"]["T"],
                    "steps": info.get("step"), "wall_s": info.get("wall_s")}
    arch = info.get("architecture", {})
    net = EGNNDynamics(in_node_nf=arch.get("in_node_nf", 6), hidden=arch.get("hidden", 128),
                       n_layers=arch.get("n_layers", 4), coords_range=arch.get("coords_range", 15.0))
    net.load_state_dict(sd)
    net.eval()
    for p_ in net.parameters():
        p_.requires_grad_(False)
    info.setdefault("n_params", count_parameters(net))
    info["checkpoint_sha256"] = sha256_bytes(data)
    model = EmbeddedModel(net, Schedule(info.get("T", 1000)), info)
    if autocast == "bf16":
        model.autocast_dtype = torch.bfloat16
    return model.to(device)
