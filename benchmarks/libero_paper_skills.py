"""This project's skill rule on the paper's own LIBERO results: the mean change per category (docs/libero.md).

The per-task changes (RetoVLA SR - SmolVLA SR, %p) are the paper's appendix tables (`tab:appendix_spatial`,
`tab:appendix_object`, `tab:appendix_goal`, `tab:appendix_10`); the categories are `skills.benchmark_skills()`
(hf-libero's task files, no simulator). The paper's Fig. 6 reports Working Memory +11.5 %p and Global & 3D
Spatial Reasoning +9.0 %p with its own, unpublished assignment.

Run: `.venv/bin/python benchmarks/libero_paper_skills.py`
"""

from __future__ import annotations

import argparse

from retovla.suites.libero.skills import CATEGORIES, benchmark_skills

PAPER_CHANGES = {
    "libero_spatial": [-8, -8, 6, 16, 12, -18, 4, 10, -12, 2],
    "libero_object": [2, -8, 6, 0, -12, 0, 2, 10, 14, -4],
    "libero_goal": [14, 6, -2, -2, -4, -8, 8, 0, -10, -2],
    "libero_10": [-4, 18, 10, 6, -8, 12, -10, 12, -10, -26],
}
PAPER_MSR_CHANGES = {"libero_spatial": 0.4, "libero_object": 1.0, "libero_goal": 0.0, "libero_10": 0.0}


def change(task: str) -> int:
    suite, index = task.split("/")
    return PAPER_CHANGES[suite][int(index)]


def main() -> None:
    for suite, changes in PAPER_CHANGES.items():  # the transcription against the tables' own MSR rows
        assert round(sum(changes) / len(changes), 1) == PAPER_MSR_CHANGES[suite], suite
    skills = benchmark_skills()
    print("| Skill (this project's rule) | Tasks | Mean change in the paper's appendix tables |")
    print("|---|---|---|")
    for category in CATEGORIES:
        changes = [change(t) for t, found in skills.items() if category in found]
        print(f"| {category} | {len(changes)} | {sum(changes) / len(changes):+.1f}%p |")


if __name__ == "__main__":
    argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter).parse_args()
    main()
