"""Spatial attention maps (the paper's Fig. 7): where on each camera image the action expert looks.

  map_c[p]   = 1/(N_q H L) sum_l sum_h sum_i alpha_{i,p}^{(l,h)}   for patch p of camera c
               (averaged over the analysed frames; sums over p to camera c's share of M_img)
  diff_c     = map_c(RetoVLA) - map_c(baseline)                   (Fig. 7c-d; blue = less attention)
  top patches: the patches with the largest increase               (Fig. 7e)

The same on alpha renormalised over the non-register keys (ours, issue 16: `patch_attention(records,
renormalised=True)`) separates a real shift from the (1 - M_reg) scaling that register keys joining
the softmax give every patch.

Patches are in the vision encoder's row-major order on the image the model sees (resized with
padding to `resize_imgs_with_padding`), so an N-patch map is a sqrt(N) x sqrt(N) grid over it.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


def grid_side(num_patches: int) -> int | None:
    """Side of the square patch grid, or None when the patches do not form one."""
    side = math.isqrt(num_patches)
    return side if side * side == num_patches else None


def mean_maps(per_camera: dict[str, Tensor]) -> dict[str, dict]:
    """{camera: {"grid": side, "mean": N_img list}} from per-frame maps (camera: frames x N_img)."""
    return {key: {"grid": grid_side(m.shape[1]), "mean": m.mean(0).tolist()} for key, m in per_camera.items()}


def difference_maps(reto: dict[str, dict], baseline: dict[str, dict], top: int = 5) -> dict[str, dict]:
    """Per camera: RetoVLA minus baseline map, and up to `top` patches whose attention increased most
    (only patches that gained attention are listed)."""
    out = {}
    for key in reto:
        if key not in baseline or len(reto[key]["mean"]) != len(baseline[key]["mean"]):
            raise ValueError(
                f"camera {key}: the two checkpoints see different patch grids; compare checkpoints trained "
                "with the same cameras and image size."
            )
        diff = torch.tensor(reto[key]["mean"]) - torch.tensor(baseline[key]["mean"])
        side = reto[key]["grid"]
        order = [p for p in diff.argsort(descending=True)[:top].tolist() if diff[p] > 0]
        out[key] = {
            "grid": side,
            "difference": diff.tolist(),
            "top_patches": [
                {
                    "patch": p,
                    "row": None if side is None else p // side,
                    "col": None if side is None else p % side,
                    "increase": diff[p].item(),
                }
                for p in order
            ],
        }
    return out


def model_view(image: Tensor, config) -> Tensor:
    """The camera image (3 x H x W in [0, 1]) as the model sees it: LeRobot's resize with padding."""
    from lerobot.policies.smolvla.modeling_smolvla import resize_with_pad  # heavy: SmolVLA's modeling (transformers)

    size = config.resize_imgs_with_padding
    if size is None:
        return image
    return resize_with_pad(image[None].float(), size[1], size[0], pad_value=0)[0]
