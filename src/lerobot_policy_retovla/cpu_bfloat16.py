"""bfloat16 weights on a CPU that has no bfloat16 instructions: say so once, with the fix.

`load_vlm_weights=true` (every policy built on pretrained SmolVLM2 weights) leaves the VLM and most of
the action expert in bfloat16. On a CPU without AVX512-BF16 or AMX, PyTorch runs those matmuls without
bfloat16 hardware: on this project's AVX2 machine (AMD EPYC, 2 cores) a 2048^3 bfloat16 matmul ran at
0.28-0.29 GFLOP/s against 85-154 GFLOP/s in float32, and a full-shape SmolVLA chunk took 18-23 s in this
layout against 3.2 s in float32 (docs/performance.md, "The pretrained layout"). Casting the policy to
float32 keeps the weights' values (bfloat16 -> float32 is exact) and removes the penalty.
"""

from __future__ import annotations

import torch
from torch import nn


def native_bfloat16_cpu() -> bool:
    """Whether this CPU has bfloat16 matmul instructions (AVX512-BF16 or AMX tiles)."""
    checks = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    return any(getattr(torch.cpu, name, lambda: False)() for name in checks)


def slow_bfloat16_message(module: nn.Module, device: torch.device | str) -> str | None:
    """The warning for `module` running on `device`, or None when there is nothing to warn about."""
    if torch.device(device).type != "cpu" or native_bfloat16_cpu():
        return None
    bf16 = sum(p.numel() for p in module.parameters() if p.dtype == torch.bfloat16)
    if not bf16:
        return None
    total = sum(p.numel() for p in module.parameters())
    return (
        f"{bf16 / total:.0%} of this policy's weights are bfloat16 (load_vlm_weights=true keeps the VLM and most "
        f"of the action expert in bfloat16) and this CPU ({torch.backends.cpu.get_cpu_capability()}) has no "
        "bfloat16 instructions (AVX512-BF16 or AMX), so inference is far slower than in float32 (full shape, "
        "2-core AVX2 machine: 18-23 s per chunk against 3.2 s). Cast it first: `policy.float()` (exact: the "
        "bfloat16 values are kept), or `retovla evaluate --float32`."
    )
