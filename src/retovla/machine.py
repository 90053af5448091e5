"""What a figure was measured on: the CPU, the instruction sets that change float results, the stack.

Floating-point results differ between the CPUs this project runs on (an Intel Xeon with AMX, an AMD EPYC
with AVX2 only, one with AVX-512 and AVX512-BF16) unless the kernels are pinned, so every report and
benchmark names them with `describe()`, with the stack and the project's commit it ran from.
"""

from __future__ import annotations

import os
import platform
import subprocess
from importlib import metadata
from pathlib import Path

#: The /proc/cpuinfo flags that select different float kernels in oneDNN / MKL / ATen.
ISA_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_tile")
#: The packages whose versions move numbers.
STACK = ("lerobot", "torch", "transformers")


def cpu() -> dict[str, object]:
    """{"model": the CPU's model name, "cores": usable cores, "flags": those of ISA_FLAGS present}."""
    name, flags = platform.processor() or platform.machine(), set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and name in ("", platform.machine(), platform.processor()):
                name = value.strip()
            elif key.strip() == "flags":
                flags = set(value.split())
    except OSError:
        pass
    return {"model": name, "cores": len(os.sched_getaffinity(0)), "flags": [f for f in ISA_FLAGS if f in flags]}


def stack() -> dict[str, str]:
    """{package: version} of STACK (absent packages left out)."""
    versions = {}
    for package in STACK:
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            continue
    return versions


def commit(source: Path = Path(__file__).parent) -> str:
    """The project's commit the code ran from: the short hash of the git checkout holding `source`, with
    "+changes" when tracked files differ from it; the installed version outside a checkout."""

    def git(*args: str) -> str:
        done = subprocess.run(["git", "-C", str(source), *args], capture_output=True, text=True, timeout=10)
        return done.stdout.strip() if done.returncode == 0 else ""

    try:
        head = git("rev-parse", "--short=7", "HEAD")
        changed = head and git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.TimeoutExpired):
        head = changed = ""
    if not head:
        try:
            return "version " + metadata.version("lerobot_policy_retovla")
        except metadata.PackageNotFoundError:
            return "unknown"
    return head + ("+changes" if changed else "")


def describe() -> str:
    """One line: 'AMD EPYC, 2 cores (avx2, avx512f, avx512_bf16); lerobot 0.7.1, torch 2.14.1, ...; retovla
    commit 5c78c31'."""
    c, s = cpu(), stack()
    flags = ", ".join(c["flags"]) or "none of " + "/".join(ISA_FLAGS)
    versions = ", ".join(f"{k} {v}" for k, v in s.items())
    return f"{c['model']}, {c['cores']} cores ({flags}); {versions}; retovla commit {commit()}"
