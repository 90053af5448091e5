"""`retovla`: the project's commands. Each is a thin call into a module; run `retovla COMMAND --help`."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def _tiny_vlm(args: argparse.Namespace) -> None:
    from lerobot_policy_retovla.vlm_home import ensure_tiny_vlm

    print(ensure_tiny_vlm(args.preset, rebuild=args.rebuild))


def _demo(args: argparse.Namespace) -> None:
    from .demo import DemoSettings, run_demo

    settings = DemoSettings(
        out=Path(args.out),
        steps=args.steps,
        episodes=args.episodes,
        eval_episodes=args.eval_episodes,
        seed=args.seed,
        fresh=args.fresh,
    )
    report = run_demo(settings)
    print(report.read_text())
    print(f"report: {report}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="retovla",
        description="RetoVLA (SmolVLA + register tokens) research toolkit. The policy itself is the LeRobot "
        "plugin `--policy.type=retovla`; these commands build the offline pieces around it.",
    )
    sub = parser.add_subparsers(dest="command", required=True)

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

    p = sub.add_parser(
        "demo",
        help="quick main job: train SmolVLA (K=0) and RetoVLA (K=2) on the toy spatial task and compare",
        description="Builds the tiny VLM and a toy dataset, trains both policies with lerobot-train, evaluates "
        "them closed-loop on held-out seeds and writes OUT/report.md. Finished phases are reused.",
    )
    p.add_argument("--out", default="runs/demo", help="output folder (default: runs/demo)")
    p.add_argument("--steps", type=int, default=600, help="training steps per policy (default: 600)")
    p.add_argument("--episodes", type=int, default=24, help="scripted training episodes (default: 24)")
    p.add_argument("--eval-episodes", type=int, default=40, help="held-out rollouts per policy (default: 40)")
    p.add_argument("--seed", type=int, default=0, help="data seed (default: 0)")
    p.add_argument("--fresh", action="store_true", help="redo every phase instead of reusing finished ones")
    p.set_defaults(func=_demo)
    return parser


def main(argv: list[str] | None = None) -> None:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except (ValueError, RuntimeError, FileNotFoundError) as err:
        print(f"retovla {args.command}: error: {err}", file=sys.stderr)
        raise SystemExit(1) from None


if __name__ == "__main__":
    main()
