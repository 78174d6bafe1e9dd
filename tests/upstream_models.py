"""Tiny random-weight EDM / UniGEM models for the tests: the product's own demo-model builders
(:mod:`stomax.demo`, behind ``stomax demo-model``), built with an upstream checkout's own code at
run time (never copied)."""
from __future__ import annotations

from stomax.demo import build_model, save_model_dir, tiny_args  # noqa: F401
