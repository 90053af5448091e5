"""`retovla libero ...`: offline LIBERO setup check, scripted demos, evaluation and the paper's tables."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

SUITE_HELP = "libero_spatial, libero_object, libero_goal or libero_10"


def _task_ids(text: str | None) -> list[int] | None:
    if text is None:
        return None
    try:
        return [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise ValueError(f"--tasks takes comma-separated task indices such as 0,3,9; got {text!r}.") from None


def _check(args: argparse.Namespace) -> None:
    from .sim import libero_setup

    if args.fix:
        print(f"assets: {libero_setup.link_assets()} -> {libero_setup.bundled_assets_dir()}")
        libero_setup.install_robosuite_macros()
    found = libero_setup.problems()
    if found:
        raise RuntimeError("LIBERO can not run offline here:\n  - " + "\n  - ".join(found))
    print(f"LIBERO offline: ok (assets {libero_setup.libero_benchmark_dir() / 'assets'})")
    if args.build:
        from .sim.libero import SUITES, make_env

        for suite in SUITES:
            env = make_env(suite, 0, image_size=64, init_states=True)
            env.reset(seed=0)
            print(f"{suite} task 0 builds and resets: {env.task_description}")
            env.close()


def _generate(args: argparse.Namespace) -> None:
    from .sim.libero_demos import LiberoDemoSettings, generate_libero_dataset, generation_table

    settings = LiberoDemoSettings(
        suite=args.suite,
        task_ids=_task_ids(args.tasks),
        episodes=args.episodes,
        image_size=args.image_size,
        fast_render=args.fast_render,
        action_noise=args.action_noise,
    )
    _, report = generate_libero_dataset(args.out, settings)
    print(generation_table(report))
    print(f"{report.episodes} episodes in {report.seconds:.0f} s ({60 * report.episodes / report.seconds:.1f}/min)")


def _evaluate(args: argparse.Namespace) -> None:
    from .evaluation import load_checkpoint
    from .libero_eval import evaluate_libero, save

    policy, pre, post = load_checkpoint(args.checkpoint, args.n_action_steps, args.device)
    results = evaluate_libero(
        policy,
        pre,
        post,
        args.suite,
        _task_ids(args.tasks),
        args.episodes,
        image_size=args.image_size,
        fast_render=args.fast_render,
        episode_length=args.episode_length,
        batch_size=args.batch_size,
    )
    results["checkpoint"] = str(args.checkpoint)
    save(results, args.out)
    for task_id, t in results["tasks"].items():
        print(f"task {task_id}: {t['successes']}/{t['episodes']}  {results['languages'][task_id]}")
    print(f"protocol: {json.dumps(results['protocol'])}")
    print(f"-> {args.out}")


def _tables(args: argparse.Namespace) -> None:
    from .libero_tables import load_results, tables_markdown

    text = tables_markdown(
        [load_results(p) for p in args.baseline],
        [load_results(p) for p in args.candidate],
        args.baseline_name,
        args.candidate_name,
    )
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    print(text)


def add_libero_parser(sub) -> None:
    """Register `retovla libero {check,generate,evaluate,tables}`."""
    top = sub.add_parser(
        "libero",
        help="LIBERO offline: check the setup, record scripted demos, evaluate, build the paper's tables",
        description="LIBERO (the paper's benchmark) through LeRobot's LIBERO env, fully offline on the bundled "
        "assets. Protocol: evaluation episode i of a task starts from LIBERO's fixed init state i; demos start "
        "from LIBERO's random placement (training seeds), never from those init states.",
    )
    lsub = top.add_subparsers(dest="libero_command", required=True)

    p = lsub.add_parser("check", help="say what stops LIBERO from running offline here (exit 1 if anything)")
    p.add_argument(
        "--fix",
        action="store_true",
        help="first link hf-libero's assets folder to the bundled assets (and run robosuite's setup_macros step)",
    )
    p.add_argument("--build", action="store_true", help="also build and reset task 0 of every suite")
    p.set_defaults(func=_check)

    p = lsub.add_parser(
        "generate",
        help="record scripted pick-and-place demos as a LeRobotDataset (LeRobot's LIBERO layout)",
        description="The expert reads the object and target from the task's BDDL goal, keeps only episodes that "
        "LIBERO's own success predicate accepts, and skips (and reports) tasks that are not one pick-and-place.",
    )
    p.add_argument("--out", required=True, help="new dataset folder (must not exist)")
    p.add_argument("--suite", default="libero_spatial", help=f"{SUITE_HELP} (default: libero_spatial)")
    p.add_argument("--tasks", default=None, help="comma-separated task indices (default: all 10)")
    p.add_argument("--episodes", type=int, default=10, help="successful episodes per task (default: 10)")
    p.add_argument("--image-size", type=int, default=256, help="square camera size (default: 256, as LeRobot's)")
    p.add_argument("--fast-render", action="store_true", help="no multisampling/reflections (2.4x faster)")
    p.add_argument("--action-noise", type=float, default=0.0, help="std of noise on executed arm actions")
    p.set_defaults(func=_generate)

    p = lsub.add_parser(
        "evaluate",
        help="closed-loop success of a checkpoint on LIBERO's fixed init states (per-episode JSON)",
        description="Runs a LeRobot checkpoint (RetoVLA, SmolVLA, ...) through LeRobot's eval loop with LeRobot's "
        "LIBERO env and env processor. The protocol (episodes, init states, n_action_steps, step limit, image "
        "size, rendering) is written into the JSON.",
    )
    p.add_argument("checkpoint", help="checkpoint folder (.../pretrained_model)")
    p.add_argument("--suite", default="libero_spatial", help=f"{SUITE_HELP} (default: libero_spatial)")
    p.add_argument("--tasks", default=None, help="comma-separated task indices (default: all 10)")
    p.add_argument("--episodes", type=int, default=50, help="init states per task, 1..50 (default: 50)")
    p.add_argument("--n-action-steps", type=int, default=None, help="actions executed per chunk (default: ckpt)")
    p.add_argument("--episode-length", type=int, default=None, help="step limit (default: LeRobot's per suite)")
    p.add_argument("--image-size", type=int, default=None, help="render size (default: the checkpoint's)")
    p.add_argument("--fast-render", action="store_true", help="render as demos made with --fast-render")
    p.add_argument("--batch-size", type=int, default=1, help="environments side by side (default: 1)")
    p.add_argument("--device", default="cpu", help="torch device (default: cpu)")
    p.add_argument("--out", default="libero_eval.json", help="results JSON (default: libero_eval.json)")
    p.set_defaults(func=_evaluate)

    p = lsub.add_parser(
        "tables",
        help="the paper's LIBERO tables (per task, MSR, change in %%p) from two policies' evaluations",
        description="Pairs the episodes of both policies by suite, task and init state; prints the overall table "
        "and one per suite with 95%% intervals and exact McNemar p-values.",
    )
    p.add_argument("--baseline", nargs="+", required=True, help="evaluation JSON file(s) of the baseline")
    p.add_argument("--candidate", nargs="+", required=True, help="evaluation JSON file(s) of the candidate")
    p.add_argument("--baseline-name", default="SmolVLA", help="column name (default: SmolVLA)")
    p.add_argument("--candidate-name", default="RetoVLA", help="column name (default: RetoVLA)")
    p.add_argument("--out", default=None, help="also write the markdown here")
    p.set_defaults(func=_tables)
