"""Paired episodes on video: the starts where SmolVLA and RetoVLA disagree (and a few where they agree), each
policy's episode from that start recorded again with LeRobot's video rendering, for the report's page.

Which pairs are discordant is known only once both arms are evaluated, so the main job re-runs just the chosen
test starts of each arm's last checkpoint with videos on (`record_pair_videos`): the batches of the grid that
hold them (`Suite.batches`: same envs, same seeds, same policy noise), so each re-run is the recorded episode.
Whether it is (the re-run's outcome against the recorded one) is checked and written beside every pair.

Videos go to `<out>/report/videos/seed<s>/<arm>/<task>/start<batch start>/eval_episode_<j>.mp4` (LeRobot's
names), the re-runs' records to `<out>/eval/seed<s>/<arm>_videos.json` (reused like every evaluation).
"""

from __future__ import annotations

import time
from collections import Counter, defaultdict
from dataclasses import asdict, replace
from pathlib import Path

from .arms import Arm, run_arm
from .checkpoint_evaluation import save_results
from .checkpoints import recorded_gates
from .suites.base import Batch, Suite

#: a pair's kinds, in the order the page shows them
KINDS = ("discordant", "concordant")


def plan_pairs(runs: list[dict], arm: Arm, limit: int) -> list[dict]:
    """Per task, the first `limit` discordant and the first `limit` concordant test pairs of SmolVLA (K=0) and
    `arm` (last checkpoints), over the training seeds in order, each seed's starts in order:
    [{"arm", "seed", "task", "start", "kind", "outcomes": [SmolVLA's success, the arm's]}]."""
    counts: Counter = Counter()
    chosen = []
    for seed in sorted({r["seed"] for r in runs}):
        base = {(e["task"], e["start"]): e["success"] for e in _run(runs, seed, Arm(0))["eval"]["episodes"]}
        for e in _run(runs, seed, arm)["eval"]["episodes"]:
            key = (e["task"], e["start"])
            if key not in base:
                continue
            kind = KINDS[0] if base[key] != e["success"] else KINDS[1]
            if counts[e["task"], kind] < limit:
                counts[e["task"], kind] += 1
                chosen.append(
                    {"arm": arm.name, "seed": seed, "task": e["task"], "start": e["start"], "kind": kind}
                    | {"outcomes": [bool(base[key]), bool(e["success"])]}
                )
    return chosen


def _run(runs: list[dict], seed: int, arm: Arm) -> dict:
    return next(r for r in runs if r["seed"] == seed and run_arm(r) == arm)


def video_batches(suite: Suite, grid: list[Batch], starts: set[tuple[str, int]]) -> list[Batch]:
    """The batches of the test grid that hold the episodes `starts` ({(task, start)})."""
    return [b for b in grid if any(t == b.task and b.start <= s < b.start + b.count for t, s in starts)]


def video_path(folder: Path, batch: Batch, start: int) -> Path:
    """Where `Suite.seeded_rollouts` (LeRobot's `eval_policy`) saves the video of `start` in `batch`."""
    return folder / batch.task / f"start{batch.start}" / f"eval_episode_{start - batch.start}.mp4"


def video_frames(path: Path) -> int:
    """The frames of a video: one per environment step the episode took (LeRobot renders after each step)."""
    import av  # PyAV (FFmpeg): loaded when a video is read

    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        return stream.frames or sum(1 for _ in container.decode(stream))


def replay(
    s, suite: Suite, run: dict, starts: set[tuple[str, int]], out: Path, evaluate, fresh: bool, pool=None
) -> dict:
    """The episodes `starts` of one arm's last checkpoint on the test starts, re-run with videos by `evaluate`
    (`experiment.evaluate_run`, passed in: this module sits below the job that runs it):
    {(task, start): {"success": the re-run's outcome, "steps", "video": path relative to out/report}}, and
    "seconds" (the re-run's wall time, when it ran). A missing checkpoint with no re-run made: {"error": why}."""
    arm, seed = run_arm(run), run["seed"]
    folder = out / "report" / "videos" / f"seed{seed}" / arm.name
    test = s.eval_run()
    batches = video_batches(suite, suite.batches(test), starts)
    first = suite.first_start(test)
    videos = max(start - first for _, start in starts) + 1  # LeRobot saves each task's first N episodes
    video_run = replace(test, videos=videos, videos_dir=str(folder), progress=f"videos seed {seed} {arm.label}")
    path = out / "eval" / f"seed{seed}" / f"{arm.name}_videos.json"
    paths = {key: video_path(folder, _batch_of(batches, *key), key[1]) for key in starts}
    missing = fresh or not all(p.is_file() for p in paths.values())
    started = time.perf_counter()
    checkpoint = run["train"]["checkpoint"]
    try:
        result = evaluate(s, suite, checkpoint, run["train"], path, video_run, missing, pool, batches)
    except FileNotFoundError as err:
        return {"error": str(err)}
    if "wall_s" not in result:  # made now: its wall time, checkpoint loading included, kept for the reuses
        result["wall_s"] = time.perf_counter() - started
        save_results(result, path)
    replayed = {(e["task"], e["start"]): e for e in result["episodes"]}
    return {"seconds": result["wall_s"]} | {key: _side(replayed[key], paths[key], out / "report") for key in starts}


def _batch_of(batches: list[Batch], task: str, start: int) -> Batch:
    return next(b for b in batches if b.task == task and b.start <= start < b.start + b.count)


def _side(episode: dict, video: Path, report: Path) -> dict:
    """One re-run episode: its record, its steps and video (None where the suite records no video)."""
    if not video.is_file():
        return {"episode": episode, "steps": None, "video": None}
    return {"episode": episode, "steps": video_frames(video), "video": str(video.relative_to(report))}


def record_pair_videos(s, suite: Suite, runs: list[dict], out: Path, evaluate, fresh: bool = False, pool=None) -> dict:
    """The chosen pairs of every arm against K=0 (`plan_pairs`, `s.video_pairs` of each kind per task) with
    both episodes re-run on video by `evaluate` (`experiment.evaluate_run`): {"pairs": [pair + {"sides":
    [SmolVLA's, the arm's]}], "seconds", "errors"}. Each side: the recorded outcome ("recorded"), the re-run's
    ("success"), steps, video, and for K > 0 the checkpoint's sigmoid(g) ("gate"). {"pairs": []} when
    `s.video_pairs` is 0."""
    if not s.video_pairs:
        return {"pairs": [], "seconds": 0.0, "errors": []}
    pairs = [p for arm in s.arms() if arm.k for p in plan_pairs(runs, arm, s.video_pairs)]
    wanted: dict[tuple[int, str], set] = defaultdict(set)
    for p in pairs:
        for arm in ("k0", p["arm"]):
            wanted[p["seed"], arm].add((p["task"], p["start"]))
    by_name = {(r["seed"], run_arm(r).name): r for r in runs}
    replays = {
        key: replay(s, suite, by_name[key], starts, out, evaluate, fresh, pool) for key, starts in wanted.items()
    }
    for p in pairs:
        p["sides"] = [_pair_side(p, arm, by_name[p["seed"], arm], replays[p["seed"], arm]) for arm in ("k0", p["arm"])]
    errors = sorted({r["error"] for r in replays.values() if "error" in r})
    return {"pairs": pairs, "seconds": sum(r.get("seconds", 0.0) for r in replays.values()), "errors": errors}


def _pair_side(pair: dict, name: str, run: dict, replayed: dict) -> dict:
    """One policy's side of a pair: its label, recorded and re-run outcome, steps, video and gate."""
    arm, key = run_arm(run), (pair["task"], pair["start"])
    recorded = next(e for e in run["eval"]["episodes"] if (e["task"], e["start"]) == key)
    side = {"arm": name, "label": arm.label, "recorded": bool(recorded["success"])}
    if key in replayed:  # the re-run's outcome, and whether its whole record (rewards too) is the recorded one
        episode = replayed[key]
        side |= {"success": bool(episode["episode"]["success"]), "identical": episode["episode"] == recorded}
        side |= {"steps": episode["steps"], "video": episode["video"]}
    else:
        side |= {"success": None, "identical": None, "steps": None, "video": None}
    gates = recorded_gates(run["train"]) if arm.k else {}
    return side | {"gate": gates[max(gates)] if gates else None}


def batch_spec(batches: list[Batch]) -> list[dict]:
    """The batches of a re-run as its evaluation spec records them."""
    return [asdict(b) for b in batches]
