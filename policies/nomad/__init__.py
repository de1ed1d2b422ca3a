"""NoMaD-style goal-conditioned diffusion navigation policy.

* :mod:`policies.nomad.config`: :class:`NomadConfig` and the ``paper`` / ``cpu`` presets;
* :mod:`policies.nomad.model`: image encoders, transformer fusion with goal masking, distance head;
* :mod:`policies.nomad.unet1d`: the 1D conditional U-Net noise network (FiLM);
* :mod:`policies.nomad.diffusion`: DDPM scheduler, action normalisation, loss, sampling, EMA.

Importing this package imports nothing heavy; the modules import torch.
"""
