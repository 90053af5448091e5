"""`retovla libero check`: what stops LIBERO from running offline here (the suite's own setup command)."""

from __future__ import annotations

import argparse

from . import setup as libero_setup
from .env import SUITES, make_env
from .skills import skills_markdown


def _check(args: argparse.Namespace) -> None:
    if args.fix:
        print(f"assets: {libero_setup.link_assets()} -> {libero_setup.bundled_assets_dir()}")
        libero_setup.install_robosuite_macros()
        if refreshed := libero_setup.refresh_user_config():
            print(f"config: {refreshed} rewritten for this install (it pointed at missing folders)")
    found = libero_setup.problems()
    if found:
        raise RuntimeError("LIBERO can not run offline here:\n  - " + "\n  - ".join(found))
    print(f"LIBERO offline: ok (assets {libero_setup.libero_benchmark_dir() / 'assets'})")
    if args.build:
        for suite in SUITES:
            env = make_env(suite, 0, image_size=64, init_states=True)
            env.reset(seed=0)
            print(f"{suite} task 0 builds and resets: {env.task_description}")
            env.close()


def _skills(args: argparse.Namespace) -> None:
    print(skills_markdown())


def add_libero_parser(sub) -> None:
    """Register `retovla libero check` and `skills` (demos, evaluation, tables, the GPU recipe: suite-wide commands)."""
    top = sub.add_parser(
        "libero",
        help="LIBERO offline: check the setup, list the skills (demos, evaluation, tables: retovla generate/evaluate/"
        "tables --suite libero:<suite>; the GPU recipe: retovla recipe --suite libero)",
        description="LIBERO (the paper's benchmark) through LeRobot's LIBERO env, fully offline on the bundled "
        "assets. Protocol: evaluation episode i of a task starts from LIBERO's fixed init state i; demos start "
        "from LIBERO's random placement (training seeds), never from those init states.",
    )
    lsub = top.add_subparsers(dest="libero_command", required=True)
    p = lsub.add_parser("check", help="say what stops LIBERO from running offline here (exit 1 if anything)")
    p.add_argument(
        "--fix",
        action="store_true",
        help="first link hf-libero's assets folder to the bundled assets, run robosuite's setup_macros step and "
        "rewrite a config.yaml of hf-libero's that points at missing folders (kept as config.yaml.bak)",
    )
    p.add_argument("--build", action="store_true", help="also build and reset task 0 of every suite")
    p.set_defaults(func=_check)
    p = lsub.add_parser(
        "skills",
        help="each of the 40 tasks' skill categories (the paper's Fig. 6) by the rule of docs/libero.md",
        description="Reads each task's instruction and BDDL goal from hf-libero's files (no simulator).",
    )
    p.set_defaults(func=_skills)
