"""Synthesis: noise schedules, denoisers, guidance, guided samplers, training.

Timestep convention (used everywhere in this package): the paper's t = 1..T is the code index
``i = t - 1`` in ``0..T-1``; networks are called with the index ``i`` (as diffusers and
denoising-diffusion-pytorch do), ``alpha_bar[i] = prod_{s <= i} (1 - beta_s)``, and the index
``-1`` stands for t = 0, the clean image (alpha_bar = 1).
"""
