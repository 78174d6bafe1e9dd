"""Datasets for stomax (QM9 with EDM's split)."""
