"""The embedded default model: a small E(3)-equivariant diffusion model trained by stomax on QM9
(EDM parameterisation), shipped in the package so ``stomax bench`` runs with no upstream checkout.

See :mod:`stomax.embedded.model` (network), :mod:`stomax.embedded.schedule` (polynomial_2),
:mod:`stomax.embedded.train` (training / resume) and :mod:`stomax.embedded.sample` (sampling).
"""
