"""`retovla`: the project's commands. Each is a thin call into a module; run `retovla COMMAND --help`.

A command imports its module in its handler when that module loads torch, LeRobot, scipy or matplotlib, so that
building the parser (every command, `--help`) loads none of them; the light ones are imported here.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shlex
import sys
import textwrap
from pathlib import Path

from . import records
from .data_check import check_dataset
from .export.cli import add_export_parser
from .page import render_markdown, write_page
from .presets import preset_settings, presets_help
from .recipe import STARTS, GpuRecipe, gpu_target, recipe_targets
from .serving.cli import add_serving_parsers
from .suite_args import parse_options, suite_arguments, suite_from_args, suite_help, suites_epilog
from .suites import DataBudget, EvalRun, suite_classes
from .vlm_pretrain_settings import PretrainSettings


def _tiny_vlm(args: argparse.Namespace) -> None:
    from lerobot_policy_retovla.vlm_home import ensure_tiny_vlm  # heavy: the plugin loads LeRobot, torch

    print(ensure_tiny_vlm(args.preset, rebuild=args.rebuild))


def _generate(args: argparse.Namespace) -> None:
    suite = suite_from_args(args)
    report = suite.build_data(Path(args.out), DataBudget(args.episodes, args.image_size, args.action_noise))
    for task, r in report.get("tasks", {}).items():
        print(f"{task}: kept {r.get('successes', r.get('episodes'))}/{r.get('attempts', '?')} expert episodes")
    print(f"{suite.spec}: demonstrations in {report['seconds']:.0f} s -> {args.out}")


def _evaluate(args: argparse.Namespace) -> None:
    # scipy (the statistics), LeRobot when the checkpoint loads
    from .checkpoint_evaluation import (
        PolicySource,
        evaluate_checkpoint,
        parse_shard,
        results_table,
        save_results,
        summarize_tasks,
    )

    suite = suite_from_args(args)
    source = PolicySource(args.checkpoint, args.n_action_steps, args.device, args.register_noise, args.float32)
    videos_dir = args.videos_dir or str(Path(args.out).parent / "videos")
    run = EvalRun(
        args.episodes, args.start, args.episode_length, args.image_size, args.batch_size, args.videos, videos_dir
    )
    run = dataclasses.replace(run, progress="batches", split=args.split, shift=args.shift)
    results = evaluate_checkpoint(suite, source, run, args.workers, parse_shard(args.shard))
    save_results(results, args.out)
    print(results_table(summarize_tasks(results["episodes"])))
    n, seconds, workers = len(results["episodes"]), results["seconds"], results["workers"]
    print(f"{n} episodes in {seconds:.0f} s ({workers} workers) -> {args.out}")


def _merge(args: argparse.Namespace) -> None:
    from .checkpoint_evaluation import (  # scipy (stats)
        load_results,
        merge_shards,
        results_table,
        save_results,
        summarize_tasks,
    )

    merged = merge_shards([load_results(p) for p in args.shards])
    save_results(merged, args.out)
    print(results_table(summarize_tasks(merged["episodes"], merged["tasks"])))
    print(f"{merged['shards']} shards, {len(merged['episodes'])} episodes -> {args.out}")


def _tables(args: argparse.Namespace) -> None:
    # scipy, matplotlib, LeRobot and torch (through the report's modules)
    from .checkpoint_evaluation import load_results
    from .report import comparison_tables

    plots = Path(args.out).parent if args.out else None
    if plots is not None:
        plots.mkdir(parents=True, exist_ok=True)
    baseline, candidate = [load_results(p) for p in args.baseline], [load_results(p) for p in args.candidate]
    text = comparison_tables(baseline, candidate, args.candidate_name, plots)
    if args.out:
        Path(args.out).write_text(text)
        write_page(Path(args.out).with_suffix(".html"), "SmolVLA vs " + args.candidate_name, [render_markdown(text)])
    print(text)


def _best_checkpoint(args: argparse.Namespace) -> None:
    from .checkpoint_evaluation import load_results
    from .checkpoints import best_checkpoint  # heavy: the plugin's gate classes (LeRobot, torch)

    print(best_checkpoint([load_results(p) for p in args.validation]))


def _recipe(args: argparse.Namespace) -> None:
    target = gpu_target(args.suite)
    recipe = GpuRecipe(
        target,
        args.start,
        args.steps,
        args.batch_size,
        args.decay_steps,
        args.n_action_steps,
        val_episodes=args.val_episodes,
    )
    print(recipe.script(), end="")


def _run(args: argparse.Namespace) -> None:
    from .experiment import preset, run_experiment  # heavy: the whole job (LeRobot, torch, scipy)

    overrides = {
        name: value
        for name, value in {
            "steps": args.steps,
            "episodes_per_task": args.episodes,
            "eval_episodes": args.eval_episodes,
            "eval_workers": args.eval_workers,
            "val_episodes": args.val_episodes,
            "suite": args.suite,
            "tasks": args.tasks,
            "device": args.device,
            "gpus": args.gpus,
            "train_threads": args.train_threads,
            "video_pairs": args.video_pairs,
            "vlm": args.vlm,
        }.items()
        if value is not None
    }
    if args.option:
        given = preset_settings(args.preset).get("suite_options", {})
        overrides["suite_options"] = {**given, **parse_options(args.option)}
    if args.seeds is not None:
        overrides["seeds"] = tuple(range(args.seeds))
    if args.registers is not None:
        ks = tuple(int(k) for k in args.registers.split(","))
        if 0 not in ks or len(ks) < 2:
            raise ValueError(f"--registers must list K=0 (the baseline) and at least one K > 0; got {args.registers}.")
        overrides["registers"] = ks
    if args.gates is not None:
        from .arms import parse_gates  # heavy: the plugin's gate classes (LeRobot, torch)

        overrides["gates"] = parse_gates(args.gates)
    if args.shifts is not None:
        overrides["shifts"] = tuple(part.strip() for part in args.shifts.split(",") if part.strip())
    settings = preset(args.preset, **overrides)
    command = "retovla " + shlex.join(args.argv)
    report = run_experiment(settings, args.out, fresh=args.fresh, command=command)
    print(report.read_text())
    print(f"report: {report}")


def _pretrain_vlm(args: argparse.Namespace) -> None:
    from .vlm_pretrain import pretrain_vlm  # heavy: torch, transformers, the sim suite

    fields = {f.name for f in dataclasses.fields(PretrainSettings)}
    settings = PretrainSettings(**{k: v for k, v in vars(args).items() if k in fields and v is not None})
    record = pretrain_vlm(settings, args.out)
    before, after = record["before"]["heldout"], record["after"]["heldout"]
    shuffled = record["after"]["heldout_shuffled_images"]
    print(
        f"held-out caption loss {before['loss']:.3f} -> {after['loss']:.3f} nats/token (shuffled images "
        f"{shuffled['loss']:.3f}), token accuracy {before['token_accuracy']:.1%} -> {after['token_accuracy']:.1%}"
    )
    print(f"VLM folder: {Path(args.out).resolve()} (retovla run --vlm {args.out})")


def _demo(args: argparse.Namespace) -> None:
    """`retovla demo` is `retovla run --preset demo --out runs/demo`."""
    args.preset = "demo"
    for name in (
        "suite",
        "tasks",
        "option",
        "seeds",
        "registers",
        "gates",
        "shifts",
        "device",
        "gpus",
        "train_threads",
        "video_pairs",
    ):
        setattr(args, name, None)
    _run(args)


def _analyze(args: argparse.Namespace) -> None:
    from .analysis.run import analyze_checkpoint  # heavy: LeRobot, torch, scipy, matplotlib

    result, _ = analyze_checkpoint(
        args.checkpoint,
        args.dataset,
        args.frames,
        args.out,
        baseline=args.baseline,
        rollouts=args.rollouts,
        suite=args.suite,
        episode_length=args.episode_length,
    )
    summary = {k: result[k] for k in ("masses", "gate", "action_delta") if k in result}  # means over the flow steps
    if "comparison" in result:
        summary["delta_M_img"] = result["comparison"]["delta_M_img"]
    if "noise_rollouts" in result:
        summary["noise_rollouts"] = {k: result["noise_rollouts"][k] for k in ("clean", "noise", "mcnemar")}
    if "gate_trace" in result.get("rollouts", {}):
        v = result["rollouts"]["gate_trace"]["vs_distance"]
        summary["gate_vs_distance"] = {k: v[k] for k in ("chunks", "spearman_rho", "spearman_p")}
    print(json.dumps(summary, indent=2))
    print(f"report: {Path(args.out) / 'report.md'}")


def _check_data(args: argparse.Namespace) -> None:
    problems = check_dataset(args.dataset)
    for problem in problems:
        print(f"problem: {problem}")
    if problems:
        raise SystemExit(1)
    print(f"{args.dataset}: no problems found")


def _add_tiny_vlm(sub) -> None:
    p = sub.add_parser(
        "tiny-vlm",
        help="build the offline tiny SmolVLM at its stable place and print its path",
        description="Write a tiny SmolVLM (config, random weights, locally trained tokenizer) to "
        "$RETOVLA_HOME/tiny-vlm/PRESET (default ~/.cache/retovla). Checkpoints that record this path load "
        "on any machine: a missing folder is rebuilt identically.",
    )
    p.add_argument("--preset", default="tiny", help="tiny VLM preset (default: tiny, 64 px images)")
    p.add_argument("--rebuild", action="store_true", help="rebuild even if the folder exists")
    p.set_defaults(func=_tiny_vlm)


def _add_run(sub) -> None:
    p = sub.add_parser(
        "run",
        help="the main job: train SmolVLA (K=0) and RetoVLA (K=2) on a suite, evaluate, report",
        description="Builds the tiny VLM and the suite's scripted-expert demonstrations, trains both policies with "
        "lerobot-train (same data, seeds, steps), evaluates them closed-loop on the suite's held-out starts and "
        "writes OUT/report/report.md with the per-task table (Wilson intervals, paired McNemar tests) and plots. "
        "Finished phases are reused; an interrupted training resumes from its last checkpoint.",
    )
    p.add_argument(
        "--preset",
        default="default",
        help=presets_help(),
    )
    p.add_argument("--out", default="runs/main", help="output folder (default: runs/main)")
    p.add_argument("--seeds", type=int, default=None, help="number of training seeds (mean ± std over seeds)")
    p.add_argument("--steps", type=int, default=None, help="training steps per policy")
    p.add_argument("--episodes", type=int, default=None, help="scripted demonstrations per task")
    p.add_argument("--eval-episodes", type=int, default=None, help="held-out episodes per task and policy")
    p.add_argument(
        "--val-episodes",
        type=int,
        default=None,
        help="validation episodes per task for every saved checkpoint, to pick each policy's best (0: last only)",
    )
    p.add_argument(
        "--eval-workers",
        type=int,
        default=None,
        help="evaluation processes (default: one per core); the episodes are the same for any number",
    )
    suite_arguments(p, default=None)
    p.add_argument(
        "--registers",
        default=None,
        help="register counts to compare, with 0 (default: 0,2); the paper's ablation: 0,2,4,12,16",
    )
    p.add_argument(
        "--gates",
        default=None,
        metavar="MODE[,MODE...]",
        help="gate modes to compare (docs/gates.md): scalar (the paper's), logit, query, e.g. scalar,logit,query. "
        "Each K > 0 of --registers is trained once per mode, K=0 once (it has no gate), and every arm is compared "
        "with K=0. Arms are named k2 (scalar: the names of a run without --gates) and k2_logit, k2_query "
        "(default: scalar only)",
    )
    p.add_argument(
        "--shifts",
        default=None,
        metavar="SHIFT[,SHIFT...]",
        help="also evaluate the last and best checkpoints away from the training distribution, on the same test "
        "starts: Meta-World placement (objects outside the training range), camera (cameras orbited 5 degrees); "
        "default: the preset's (none)",
    )
    p.add_argument("--device", default=None, help="cpu (default) or cuda")
    p.add_argument(
        "--gpus",
        type=int,
        default=None,
        help="> 1: data-parallel training over N processes, one per GPU (torchrun, LeRobot 0.7's launch)",
    )
    p.add_argument(
        "--train-threads",
        type=int,
        default=None,
        help="torch threads of each training run on CPU (default 1: the result does not depend on the machine's "
        "cores, and cores/N runs train side by side); 0: torch's default, one per core",
    )
    p.add_argument(
        "--video-pairs",
        type=int,
        default=None,
        metavar="N",
        help="per task, up to N discordant and N concordant test pairs re-run on video after the evaluations and "
        "shown side by side in OUT/report/report.html (default: 2; 0: none)",
    )
    p.add_argument(
        "--vlm",
        default=None,
        metavar="DIR",
        help="a VLM folder both policies start from, with load_vlm_weights=true (LeRobot loads it in bfloat16): "
        "e.g. the tiny VLM pretrained on the suite's frames by `retovla pretrain-vlm` (default: the tiny VLM, "
        "random weights)",
    )
    p.add_argument("--fresh", action="store_true", help="redo every phase instead of reusing finished ones")
    p.set_defaults(func=_run)


def _add_pretrain_vlm(sub) -> None:
    d = PretrainSettings()
    p = sub.add_parser(
        "pretrain-vlm",
        help="pretrain the tiny VLM on the sim suite's own frames, captioned from simulator state",
        description="Render frames of the sim suite's tasks (starts of their own: no demonstration, validation or test "
        "start; the start and frames part-way through the scripted expert's episode), caption each from simulator "
        "state ('the red cube is at the front left, right of the pallet. ...'), and train the tiny VLM (from its "
        "own weights) with the causal-LM loss on the caption tokens, the images and the task's instruction as the "
        "prompt. Writes OUT as a VLM folder (config, model.safetensors, processor and tokenizer) with "
        "retovla_vlm_pretrain.json: held-out caption loss and token accuracy before and after, and with each "
        "caption shown another frame's images (lower with the right images only if the model reads them). "
        "Then `retovla run --vlm OUT` (or benchmarks/baseline_probe.py --vlm OUT) starts both policies from it. "
        "Every choice is ours: src/retovla/vlm_pretrain.py, docs/sim.md.",
    )
    p.add_argument("--suite", default=d.suite, help="sim, or sim:<task>,<task> (default: sim, all five tasks)")
    p.add_argument("--frames", type=int, default=None, help=f"training frames over all tasks (default {d.frames})")
    p.add_argument(
        "--heldout-frames",
        type=int,
        default=None,
        help=f"held-out frames, seeds of their own (default {d.heldout_frames})",
    )
    p.add_argument(
        "--frames-per-episode",
        type=int,
        default=None,
        help=f"frames per expert episode: its start and the rest part-way through (default {d.frames_per_episode})",
    )
    p.add_argument(
        "--max-expert-steps",
        type=int,
        default=None,
        help=f"the latest control step a part-way frame is taken at (default {d.max_expert_steps})",
    )
    p.add_argument("--image-size", type=int, default=None, help=f"px, the policy's image size (default {d.image_size})")
    p.add_argument("--steps", type=int, default=None, help=f"AdamW steps (default {d.steps})")
    p.add_argument("--batch-size", type=int, default=None, help=f"frames per step (default {d.batch_size})")
    p.add_argument("--lr", type=float, default=None, help=f"peak learning rate (default {d.lr})")
    p.add_argument("--weight-decay", type=float, default=None, help=f"AdamW weight decay (default {d.weight_decay})")
    p.add_argument("--seed", type=int, default=None, help=f"seed of the batches' order (default {d.seed})")
    p.add_argument("--threads", type=int, default=None, help=f"torch threads, 0: torch's default (default {d.threads})")
    p.add_argument("--base", default=None, help=f"tiny VLM preset the weights start from (default {d.base})")
    p.add_argument("--out", required=True, help="the VLM folder to write")
    p.set_defaults(func=_pretrain_vlm)


def _add_demo(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="quick toy comparison (= retovla run --preset demo --out runs/demo)",
        description="The main job on the toy spatial task (target seen only in the image): tiny VLM, toy demos, "
        "SmolVLA and RetoVLA trained with lerobot-train, closed-loop evaluation on held-out starts, "
        "OUT/report/report.md.",
    )
    p.add_argument("--out", default="runs/demo", help="output folder (default: runs/demo)")
    p.add_argument("--steps", type=int, default=None, help="training steps per policy (default: 2000)")
    p.add_argument("--episodes", type=int, default=None, help="scripted training episodes (default: 40)")
    p.add_argument("--eval-episodes", type=int, default=None, help="held-out rollouts per policy (default: 40)")
    p.add_argument("--fresh", action="store_true", help="redo every phase instead of reusing finished ones")
    p.set_defaults(func=_demo)


def _add_generate(sub) -> None:
    p = sub.add_parser(
        "generate",
        help="record a suite's scripted-expert demonstrations as a LeRobotDataset",
        description="Roll out the suite's scripted experts from its training seeds, keep the successful episodes "
        "and write them with LeRobot's dataset writer. observation.state is the robot's proprioception only; object "
        "and goal positions are only in the images.",
    )
    p.add_argument("--out", required=True, help="new dataset folder (must not exist)")
    suite_arguments(p)
    p.add_argument("--episodes", type=int, default=10, help="successful episodes per task (default: 10)")
    p.add_argument("--image-size", type=int, default=64, help="square image size in pixels (default: 64)")
    p.add_argument("--action-noise", type=float, default=0.1, help="std of noise on executed actions (default: 0.1)")
    p.set_defaults(func=_generate)


def _add_evaluate(sub) -> None:
    p = sub.add_parser(
        "evaluate",
        help="closed-loop success of a checkpoint (or a suite's scripted expert) on held-out starts",
        description="Runs a LeRobot checkpoint folder on the suite through LeRobot's rollout loop, episode i of each "
        "task from the suite's held-out start + i (Meta-World: env seed 1000000 + i; LIBERO: init state i), "
        "rendering as the dataset generator does (cameras and size are read from the checkpoint). Writes "
        "per-episode JSON (one record shape for every suite) and prints a table.",
    )
    p.add_argument("checkpoint", help="checkpoint folder (.../pretrained_model), or 'expert'")
    suite_arguments(p)
    p.add_argument("--episodes", type=int, default=10, help="episodes per task (default: 10)")
    p.add_argument("--start", type=int, default=None, help="first env seed / init state (default: the split's first)")
    p.add_argument(
        "--split",
        choices=("test", "validation"),
        default="test",
        help="test: the held-out starts reports use (default); validation: the range for choosing a checkpoint "
        "(Meta-World seeds 500000 + i, LIBERO random placements, toy 5000 + i), never a test or training start",
    )
    p.add_argument(
        "--shift",
        default=None,
        help="evaluate away from the training distribution, on the same starts: Meta-World placement (objects "
        "outside the training range) or camera (cameras orbited 5 degrees); default: none",
    )
    p.add_argument("--n-action-steps", type=int, default=None, help="actions executed per chunk (replanning)")
    p.add_argument("--episode-length", type=int, default=None, help="step limit per episode (default: the suite's)")
    p.add_argument("--image-size", type=int, default=None, help="image size (default: the checkpoint's; expert: 64)")
    p.add_argument(
        "--batch-size",
        type=int,
        default=1,
        help="environments run side by side in one process (default: 1); part of the protocol: the policy's noise "
        "is seeded per batch, so results are reproduced with the same batch size",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="worker processes, each loading the policy once and running whole batches (default: the number of "
        "cores; 1: in this process). Any number gives the same episodes. Each holds a copy of the model in memory",
    )
    p.add_argument(
        "--shard",
        default=None,
        metavar="I/N",
        help="evaluate only shard I of N of the (task, batch) grid (every N-th batch from the I-th) into --out; "
        "`retovla merge` combines the N files into the result one run gives (e.g. a Slurm array of N jobs)",
    )
    p.add_argument("--videos", type=int, default=0, help="episodes per task to save as video (default: 0)")
    p.add_argument("--videos-dir", default=None, help="where videos go (default: next to --out)")
    p.add_argument("--device", default="cpu", help="torch device (default: cpu)")
    p.add_argument(
        "--float32",
        action="store_true",
        help="cast the policy's weights to float32 before evaluating (exact): a load_vlm_weights=true checkpoint "
        "is mostly bfloat16, which is many times slower on CPUs without AVX512-BF16/AMX",
    )
    p.add_argument("--out", default="eval.json", help="per-episode results JSON (default: eval.json)")
    p.add_argument(
        "--register-noise",
        type=float,
        default=0.0,
        help="replace R_scene by (1-s) R_scene + s N(matched mean, std); 1.0 replaces the tokens by noise outright "
        "(the paper's 'replacing the tokens with noise', its Analytical Studies); default 0",
    )
    p.set_defaults(func=_evaluate)


def _add_merge(sub) -> None:
    p = sub.add_parser(
        "merge",
        help="combine the files of `retovla evaluate --shard i/n` into the result of one run",
        description="Checks that the files are shards 0..n-1 of one evaluation (same suite, checkpoint, protocol) "
        "and writes their episodes in the order a single run gives them.",
    )
    p.add_argument("shards", nargs="+", help="the shard files (evaluation JSON)")
    p.add_argument("--out", required=True, help="the merged evaluation JSON")
    p.set_defaults(func=_merge)


def _add_tables(sub) -> None:
    p = sub.add_parser(
        "tables",
        help="the paired comparison of two policies' evaluation files, in the paper's table format",
        description="Pairs the episodes of a baseline's and a candidate's `retovla evaluate` files by (task, start) "
        "(several files: one per suite or training seed; give the training seed as 'training_seed' in a file) and "
        "prints per task each success rate with its 95% Wilson interval, the paired change and exact McNemar p, "
        "and the MSR; suites add their own tables over all their files (LIBERO: the paper's Table II, its appendix "
        "tables and the skill breakdown of its Fig. 6).",
    )
    p.add_argument("--baseline", nargs="+", required=True, help="evaluation JSON file(s) of the baseline (SmolVLA)")
    p.add_argument("--candidate", nargs="+", required=True, help="evaluation JSON file(s) of the candidate")
    p.add_argument("--candidate-name", default="RetoVLA", help="the candidate's column name (default: RetoVLA)")
    p.add_argument(
        "--out",
        default=None,
        help="also write the tables to this markdown file (their figures beside it) and as a page (same name, .html)",
    )
    p.set_defaults(func=_tables)


def _add_best_checkpoint(sub) -> None:
    p = sub.add_parser(
        "best-checkpoint",
        help="print the checkpoint folder of one training that did best on the validation split",
        description="Reads `retovla evaluate --split validation` files of one training's saved checkpoints "
        "(.../checkpoints/<step>/pretrained_model; several files per checkpoint, e.g. one per suite, are pooled) and "
        "prints the folder whose checkpoint solved the most validation episodes (ties: the later step), for "
        "evaluating it on the test starts. Test-split files are refused.",
    )
    p.add_argument("validation", nargs="+", help="validation evaluation JSON files of one training's checkpoints")
    p.set_defaults(func=_best_checkpoint)


def _add_recipe(sub) -> None:
    d = argparse.Namespace(**{f.name: f.default for f in dataclasses.fields(GpuRecipe)})  # defaults, for --help
    targets = recipe_targets()
    p = sub.add_parser(
        "recipe",
        help="print a suite's paper-scale GPU commands: its data, both arms trained, evaluated, the tables",
        description="The paper's budget (100k steps, batch 64, K=0 vs K=2) with the schedule decaying over the "
        "run and the execution horizon stated, on a suite that has such a recipe: any data preparation, "
        "lerobot-train for both arms, `retovla evaluate` of each, `retovla tables`. Prints the shell script, runs "
        f"nothing. The choices and their sources: {' and '.join(t.docs for t in targets.values())} ('GPU recipe').",
    )
    having = " or ".join(f"{name} ({suite_classes()[name].summary or name})" for name in targets)
    p.add_argument("--suite", required=True, help=f"the suite's registry name: {having}")
    p.add_argument(
        "--start",
        choices=list(STARTS),
        default=d.start,
        help="vlm: SmolVLM2-500M's first 16 layers and a new action expert (the paper's text); smolvla_base: "
        "fine-tune lerobot/smolvla_base",
    )
    p.add_argument("--steps", type=int, default=d.steps, help=f"training steps (default {d.steps})")
    p.add_argument("--batch-size", type=int, default=d.batch_size, help=f"batch size (default {d.batch_size})")
    p.add_argument("--decay-steps", type=int, default=None, help="LR decay steps (default: the run's length)")
    p.add_argument(
        "--n-action-steps", type=int, default=d.n_action_steps, help=f"execution horizon (default {d.n_action_steps})"
    )
    p.add_argument(
        "--val-episodes",
        type=int,
        default=d.val_episodes,
        help=f"validation episodes per task for each saved checkpoint, to pick each arm's best (default "
        f"{d.val_episodes}; 0: the last checkpoints only)",
    )
    p.set_defaults(func=_recipe)


def _add_analyze(sub) -> None:
    p = sub.add_parser(
        "analyze",
        help="register analyses: attention masses, gate sweep, noise, attention maps, vs a baseline",
        description="The paper's register analyses (Fig. 4, Fig. 7, appendix) on a dataset's frames, at fixed "
        "flow-matching noise and time: the expert's cross-attention mass on register, image and other keys (M_reg, "
        "M_img) per layer and frame; the action delta ||v - v_hat|| when sigmoid(g) is swept over [0, 1] and when "
        "R_scene is replaced by Gaussian noise of matched statistics; the spatial attention map of each camera. "
        "With --baseline: Delta M_img on the same frames, per episode, and the difference maps. With --rollouts: "
        "masses per held-out episode by outcome, the closed-loop success with and without register noise, and the "
        "register gate per executed chunk against the gripper's distance to the object (gate_trace.png, "
        "gate_vs_distance.png, Spearman's rho; Meta-World gives the distance). "
        "Writes analysis.json, PNG plots, report.md and report.html (the same, as a page) to --out.",
    )
    p.add_argument("checkpoint", help="checkpoint folder (.../pretrained_model), RetoVLA or SmolVLA")
    p.add_argument("--dataset", required=True, help="LeRobotDataset folder whose frames are analysed")
    p.add_argument("--baseline", default=None, help="a K=0 / SmolVLA checkpoint to compare with (Delta M_img, maps)")
    p.add_argument("--frames", type=int, default=64, help="frames spread over the dataset (default: 64)")
    p.add_argument("--out", default="analysis", help="output folder (default: ./analysis)")
    p.add_argument(
        "--rollouts",
        type=int,
        default=0,
        help="also: N held-out episodes per task of --suite: masses by outcome, noise in closed loop, the gate "
        "along episodes against the gripper-object distance (default: 0)",
    )
    p.add_argument("--suite", default="metaworld:spatial", help=f"with --rollouts: {suite_help()}")
    p.add_argument("--episode-length", type=int, default=None, help="with --rollouts: step limit (the suite's)")
    p.set_defaults(func=_analyze)


def _records(args: argparse.Namespace) -> None:
    written = records.save_records(args.run, args.to)
    print(f"{len(written)} files of {args.run}'s records -> {args.to}")


def _add_records(sub) -> None:
    p = sub.add_parser(
        "records",
        help="copy a main-job run's records (every evaluation, training records, log lines) without checkpoints",
        description=records.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("run", help="the run's folder (retovla run's --out)")
    p.add_argument("to", help="where the records go (created; files of the same names are replaced)")
    p.set_defaults(func=_records)


def _add_check_data(sub) -> None:
    p = sub.add_parser(
        "check-data",
        help="check a LeRobotDataset folder for missing episodes, NaN/inf actions or states, broken files",
        description="Reads a LeRobotDataset v3 folder and lists what would spoil training, each with its fix: "
        "damaged metadata, episodes counted but without frames, frame counts that disagree, unreadable parquet "
        "files, NaN or inf in float features. Exit status 1 when there is a problem. Never writes.",
    )
    p.add_argument("dataset", help="the dataset folder (holding meta/ and data/)")
    p.set_defaults(func=_check_data)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="retovla",
        description=textwrap.fill(
            "RetoVLA (SmolVLA + register tokens) research toolkit. The policy itself is the LeRobot plugin "
            "`--policy.type=retovla`; these commands build the offline pieces around it.",
            width=100,
        ),
        epilog=suites_epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True)

    _add_tiny_vlm(sub)
    _add_pretrain_vlm(sub)
    _add_run(sub)
    _add_demo(sub)
    _add_generate(sub)
    _add_evaluate(sub)
    _add_merge(sub)
    _add_tables(sub)
    _add_recipe(sub)
    _add_best_checkpoint(sub)
    _add_analyze(sub)
    _add_check_data(sub)
    _add_records(sub)

    add_serving_parsers(sub)  # serve, robot-client
    add_export_parser(sub)  # export (ONNX)
    for suite in suite_classes().values():
        suite.add_cli(sub)  # a suite's own commands (retovla libero ...)
    return parser


def main(argv: list[str] | None = None) -> None:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser().parse_args(argv)
    args.argv = argv  # recorded in the report as the exact command
    try:
        args.func(args)
    except (ValueError, RuntimeError, FileNotFoundError, FileExistsError) as err:
        print(f"retovla {args.command}: error: {err}", file=sys.stderr)
        raise SystemExit(1) from None


if __name__ == "__main__":
    main()
