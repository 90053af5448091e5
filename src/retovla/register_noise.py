"""The paper's register-noise test: the registers' scene summary R_scene replaced by Gaussian noise of its own
statistics while a block runs, in the evaluation (`retovla evaluate --register-noise`) and in the analysis.

Below both (the evaluation loads a policy with the noise on; the analysis measures its effect), on the policy's
modules only (`policy.model.spatial_aggregator`).
"""

from __future__ import annotations

from contextlib import contextmanager

import torch


@contextmanager
def register_noise(policy, scale: float = 1.0, seed: int | None = 0):
    """Replace R_scene by (1 - scale) R_scene + scale N, N Gaussian with R_scene's mean and std.

    scale 1 is the paper's noise replacement; scale 0 changes nothing. N is drawn from a generator seeded
    with `seed`, or with seed None from torch's global one (which the evaluation seeds per batch, so that
    batches run in any order or process draw the same noise).
    """
    generator = None if seed is None else torch.Generator().manual_seed(seed)

    def replace(module, args, r_scene):
        noise = torch.randn(r_scene.shape, generator=generator).to(r_scene) * r_scene.std() + r_scene.mean()
        return (1.0 - scale) * r_scene + scale * noise

    handle = policy.model.spatial_aggregator.register_forward_hook(replace)
    try:
        yield
    finally:
        handle.remove()
