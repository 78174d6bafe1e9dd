"""Shared fixtures: upstream checkouts for integration tests (skipped, with the reason, when unset)."""
from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

UPSTREAMS = {
    "edm": ("STOMAX_EDM_REPO", "equivariant_diffusion/en_diffusion.py"),
    "geobfn": ("STOMAX_GEOBFN_REPO", "core/model/bfn/bfn_base.py"),
    "unigem": ("STOMAX_UNIGEM_REPO", "equivariant_diffusion/en_diffusion.py"),
    # the reference evaluation code of "GEOM-Drugs Revisited" (isayevlab/geom-drugs-3dgen-evaluation)
    "revisited": ("STOMAX_REVISITED_REPO", "geom_utils/molecule_stability.py"),
}


def upstream_repo(name: str) -> Path:
    """The checkout named by the env var, or a visible skip saying how to enable the test."""
    var, marker = UPSTREAMS[name]
    value = os.environ.get(var)
    if not value:
        pytest.skip(f"{var} is not set: point it at a checkout of the upstream {name} repository "
                    f"to run this integration test")
    path = Path(value).expanduser().resolve()
    if not (path / marker).is_file():
        pytest.fail(f"{var}={value} is not a {name} checkout (no {marker})")
    return path


@pytest.fixture
def edm_repo() -> Path:
    return upstream_repo("edm")


@pytest.fixture
def geobfn_repo() -> Path:
    return upstream_repo("geobfn")


@pytest.fixture
def unigem_repo() -> Path:
    return upstream_repo("unigem")


@pytest.fixture(scope="module")
def one_torch_thread():
    """Tiny models: torch's intra-op threads only contend (100x slower on a busy 2-core box)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
