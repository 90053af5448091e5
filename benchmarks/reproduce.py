"""Does a rerun reproduce a committed report? Compare two main-job report folders number for number.

    python benchmarks/reproduce.py runs/main/report docs/results/main_default \
        --out docs/results/repro/main_default_rerun_$(date +%F).json

Compared: summary.json's comparisons (every arm, task, count and interval, at the last checkpoint and at the
best on validation) and every table row of report.md (the validation tables, the gate, the losses; not the paired
episodes on video, which reports before issue 37 lack). The record names the machine, stack and commit the rerun
was checked on; the reference names its own in its report.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from retovla import machine
from retovla.page import PAIRS_TITLE

COMPARED = ("comparisons", "comparisons_best_on_validation")


def _without_times(value):
    """The value with every wall-clock entry (`wall_s`, `*_seconds`) left out: they differ on every run."""
    if isinstance(value, dict):
        return {k: _without_times(v) for k, v in value.items() if k != "wall_s" and not k.endswith("seconds")}
    if isinstance(value, list):
        return [_without_times(v) for v in value]
    return value


def table_rows(report: Path) -> list[str]:
    """The markdown table rows of report.md (lines starting with '|'), separator rows left out, and those of
    its paired episodes on video (`retovla.page`: the re-runs' steps, reports before issue 37 have none)."""
    rows, in_pairs = [], False
    for line in report.read_text().splitlines():
        if line.startswith("## "):
            in_pairs = line == PAIRS_TITLE
        if line.startswith("|") and not in_pairs:
            rows.append(line.strip())
    return [row for row in rows if set(row) - set("|-: ")]


def compare(run: Path, reference: Path) -> dict:
    """{summary key: equal} for COMPARED, and the table rows found in only one of the two reports."""
    ours, theirs = (json.loads((folder / "summary.json").read_text()) for folder in (run, reference))
    equal = {key: _without_times(ours.get(key)) == _without_times(theirs.get(key)) for key in COMPARED}
    rows, reference_rows = table_rows(run / "report.md"), table_rows(reference / "report.md")
    return {
        "summary_equal": equal,
        "table_rows": len(reference_rows),
        "rows_only_in_run": [r for r in rows if r not in reference_rows],
        "rows_only_in_reference": [r for r in reference_rows if r not in rows],
        "reproduced": all(equal.values()) and rows == reference_rows,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path, help="the rerun's report folder (holding report.md and summary.json)")
    parser.add_argument("reference", type=Path, help="the committed report folder it should reproduce")
    parser.add_argument("--out", type=Path, default=None, help="write the record (JSON) here")
    parser.add_argument("--note", default="", help="how the rerun was made (its command, commit, conditions)")
    args = parser.parse_args()
    for folder in (args.run, args.reference):
        missing = [name for name in ("report.md", "summary.json") if not (folder / name).is_file()]
        if missing:
            parser.error(f"{folder} lacks {', '.join(missing)}: give a main job's report folder (OUT/report).")
    record = {
        "run": str(args.run),
        "reference": str(args.reference),
        "note": args.note,
        "run_machine": next(
            (line for line in (args.run / "report.md").read_text().splitlines() if line.startswith("Machine:")), ""
        ),
        "checked_on": machine.describe(),
        "cpu": machine.cpu(),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        **compare(args.run, args.reference),
    }
    text = json.dumps(record, indent=1)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
