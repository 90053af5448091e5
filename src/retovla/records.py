"""A main-job run's records: what its report and a continued run need, without checkpoints or data.

    retovla records runs/stats docs/results/stats_default/records

copies, under the same relative paths, every evaluation result (`eval/**/*.json`: each episode's outcome,
so a reader can redo the paired tests), each finished training's `done.json` and `command.json`, and of its
lerobot-train logs only the lines the report reads (loss and sigmoid(g) per logged step); for each dataset
it writes `data/<key>.sha256` (the sha256 of each file's content, `data_listing`) beside a copy of its generation
report.

Copied back into the run's folder (`cp -r RECORDS/. OUT/`, same absolute OUT: the recorded lerobot-train
commands name it), the main job reuses every finished training and evaluation without their checkpoints
(`checkpoints.record_checkpoints`), regenerates the data and checks them against the listing (`check_data`:
the same data the finished trainings saw, or an error), and trains and evaluates only what is missing.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
from pathlib import Path

from .suites.base import GENERATION_FILE
from .training import LOG_LINE


def save_records(out: str | Path, to: str | Path) -> list[Path]:
    """Write the records of the run in `out` under `to`; return the files written. `to` may hold older ones."""
    out, to = Path(out).resolve(), Path(to)
    if not (out / "train").is_dir():
        raise FileNotFoundError(f"{out} holds no main-job run (no train/ folder); pass the run's --out folder.")
    from .checkpoints import record_checkpoints  # heavy: the plugin's gate classes (LeRobot, torch)

    written = [_copy(source, to / source.relative_to(out)) for source in sorted(out.glob("eval/**/*.json"))]
    for done in sorted(out.glob("train/seed*/*/done.json")):  # finished trainings only (one running is redone)
        record = record_checkpoints(json.loads(done.read_text()))  # with its checkpoints' steps and gates
        written.append(_write(to / done.relative_to(out), json.dumps(record, indent=2)))
        if (done.parent / "command.json").is_file():
            written.append(_copy(done.parent / "command.json", to / done.parent.relative_to(out) / "command.json"))
        for log in sorted(done.parent.glob("train*.log")):
            lines = re.findall(LOG_LINE + ".*", log.read_text(errors="ignore"))
            written.append(_write(to / log.relative_to(out), "".join(f"INFO{line}\n" for line in lines)))
    for generation in sorted(out.glob(f"data/*/{GENERATION_FILE}")):
        key = generation.parent.name
        written.append(_copy(generation, to / "data" / f"{key}.{GENERATION_FILE}"))
        written.append(_write(data_listing_path(to / "data" / key), data_listing(generation.parent)))
    return written


def data_listing(root: Path) -> str:
    """One line per file under `root` (but the generation report, which holds timings): the sha256 of its
    content and its relative path, sorted. A parquet file's content is its table without the schema metadata
    (Arrow IPC bytes): LeRobot's writer puts run-specific metadata in the file, so equal data give other bytes."""
    lines = []
    for path in sorted(p for p in root.rglob("*") if p.is_file() and p.name != GENERATION_FILE):
        lines.append(f"{_content_hash(path)}  {path.relative_to(root)}\n")
    return "".join(lines)


def data_listing_path(root: Path) -> Path:
    """Where a run's records keep the listing of its dataset `root`: `data/<key>.sha256` beside it."""
    return root.parent / f"{root.name}.sha256"


def check_data(root: Path) -> None:
    """ValueError naming the files, if `root` (a dataset the main job generated or reuses) differs from the
    listing a run's records keep beside it (`data_listing_path`); nothing to check without one."""
    listing = data_listing_path(root)
    if not listing.is_file():
        return
    kept, now = (set(text.splitlines()) for text in (listing.read_text(), data_listing(root)))
    if kept != now:
        differ = sorted({line.split("  ", 1)[1] for line in kept ^ now})
        raise ValueError(
            f"The data generated in {root} differ from those the run's finished trainings saw ({listing}): "
            f"{', '.join(differ)}. Their results are not comparable with new ones: pass --fresh to redo the run."
        )


def _content_hash(path: Path) -> str:
    if path.suffix != ".parquet":
        return hashlib.sha256(path.read_bytes()).hexdigest()
    import pyarrow as pa  # pyarrow: loaded when a parquet file is hashed
    import pyarrow.parquet as pq

    table = pq.read_table(path).replace_schema_metadata(None)
    stream = pa.BufferOutputStream()
    with pa.ipc.new_stream(stream, table.schema) as writer:
        writer.write_table(table)
    return hashlib.sha256(stream.getvalue().to_pybytes()).hexdigest()


def _copy(source: Path, target: Path) -> Path:
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(source, target)
    return target


def _write(target: Path, text: str) -> Path:
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(text)
    return target
