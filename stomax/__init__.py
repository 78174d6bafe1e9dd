"""stomax: the DDPM / DDIM / StoMax sampler family for trained 3D molecule generators."""
__version__ = "0.1.0"
