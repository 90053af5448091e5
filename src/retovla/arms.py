"""The main job's arms and their one naming: an arm is a register count K and, for K > 0, a gate mode.

`experiment.py` (folders, files) and `report.py` (sections, plots, summary.json) both name arms through
this module, so neither imports the other. The paper's gate, `scalar`, keeps the names the job always
had; another mode adds its name:

  Arm(0)           k0          summary key "0"         SmolVLA
  Arm(2)           k2          summary key "2"         RetoVLA (K=2)
  Arm(2, "logit")  k2_logit    summary key "2_logit"   RetoVLA (K=2, logit gate)

K = 0 has no registers and so no gate: it is one arm, whatever the gate modes compared.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from lerobot_policy_retovla.registers import GATES, PAPER_GATE

DEFAULT_GATE = PAPER_GATE  # the paper's eq. 2-3
_NAME = re.compile(r"k(\d+)(?:_([a-z]+))?")


@dataclass(frozen=True, order=True)
class Arm:
    k: int
    gate: str = DEFAULT_GATE

    def __post_init__(self) -> None:
        if self.k < 0:
            raise ValueError(f"a register count is 0 or more; got K={self.k}.")
        if self.gate not in GATES:
            raise ValueError(f"unknown gate mode {self.gate!r}; choose from {', '.join(GATES)}.")
        if self.k == 0 and self.gate != DEFAULT_GATE:
            raise ValueError(f"K=0 has no registers and so no gate; got gate {self.gate!r} for K=0.")

    @property
    def name(self) -> str:
        """Folder and file stem: `k2` (the paper's scalar gate), `k2_logit`."""
        return f"k{self.k}" if self.gate == DEFAULT_GATE else f"k{self.k}_{self.gate}"

    @property
    def key(self) -> str:
        """summary.json's key: `2`, `2_logit` (the name without its `k`)."""
        return self.name[1:]

    @property
    def label(self) -> str:
        """The policy's name in tables and plots."""
        if self.k == 0:
            return "SmolVLA"
        return f"RetoVLA (K={self.k})" if self.gate == DEFAULT_GATE else f"RetoVLA (K={self.k}, {self.gate} gate)"


def parse_arm(name: str) -> Arm:
    """The arm of a folder name (`k2`, `k2_logit`); `Arm.name`'s inverse."""
    match = _NAME.fullmatch(name)
    if not match:
        raise ValueError(f"{name!r} is not an arm's name; arms are named k<K> or k<K>_<gate>, e.g. k2, k2_logit.")
    k, gate = int(match.group(1)), match.group(2)
    if gate == DEFAULT_GATE:
        raise ValueError(f"{name!r}: the scalar gate's arm is named k{k}, without its mode.")
    return Arm(k, gate or DEFAULT_GATE)


def run_arm(run: dict) -> Arm:
    """The arm of one of the job's run records ({"k": ..., "gate": ...}; no "gate": the scalar gate)."""
    return Arm(run["k"], run.get("gate", DEFAULT_GATE))


def parse_gates(text: str) -> tuple[str, ...]:
    """`--gates`'s value, e.g. "scalar,logit,query", as a tuple of distinct known modes."""
    modes = tuple(part.strip() for part in text.split(","))
    if not text.strip() or "" in modes:
        raise ValueError(
            f"--gates takes gate modes separated by commas, e.g. scalar,logit,query; got {text!r} (an empty mode)."
        )
    return check_gates(modes)


def check_gates(modes: tuple[str, ...]) -> tuple[str, ...]:
    """The modes, checked: at least one, each known, none twice."""
    if not modes:
        raise ValueError(f"gates must name at least one gate mode of {', '.join(GATES)}.")
    unknown = [m for m in modes if m not in GATES]
    if unknown:
        raise ValueError(
            f"unknown gate mode {', '.join(map(repr, unknown))}; choose from {', '.join(GATES)} (docs/gates.md)."
        )
    twice = sorted({m for m in modes if modes.count(m) > 1})
    if twice:
        raise ValueError(f"gate mode {', '.join(map(repr, twice))} listed twice; name each mode once.")
    return tuple(modes)


def plan_arms(registers: tuple[int, ...], gates: tuple[str, ...] | None) -> list[Arm]:
    """Every arm to train, in order: each K > 0 once per gate mode, K = 0 once. `gates=None` is the job
    without `--gates`: one arm per K under the scalar gate's names (the gate `policy_extra` may set)."""
    modes = (DEFAULT_GATE,) if gates is None else check_gates(tuple(gates))
    return [Arm(k) if k == 0 else Arm(k, gate) for k in registers for gate in (modes if k else modes[:1])]
