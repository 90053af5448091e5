"""The one spelling of a suite on every `retovla` command line: `--suite`, `--tasks`, `--option KEY=VALUE`, and
their help, made from the registry (each suite's `examples`, `tasks_help`, `option_examples`, `summary`)."""

from __future__ import annotations

import argparse

from .suites import Suite, get_suite, suite_classes


def suite_from_args(args: argparse.Namespace) -> Suite:
    """The suite `--suite` names, with `--tasks` and `--option KEY=VALUE` (the suite's own settings)."""
    return get_suite(args.suite, parse_options(args.option), args.tasks)


def parse_options(pairs: list[str] | None) -> dict:
    """`--option KEY=VALUE` pairs as a suite's options (true/false, comma lists and integers read as such)."""
    options = {}
    for pair in pairs or []:
        key, sep, value = pair.partition("=")
        if not sep:
            raise ValueError(f"--option takes KEY=VALUE (e.g. cameras=corner2,topview); got {pair!r}.")
        options[key.strip().replace("-", "_")] = _option_value(value.strip())
    return options


def _option_value(text: str) -> bool | tuple | int | str:
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    if "," in text:
        return tuple(part.strip() for part in text.split(",") if part.strip())
    try:
        return int(text)
    except ValueError:
        return text


def suite_help() -> str:
    """`--suite`'s help, from the registry: each suite's spellings (`Suite.examples`, else its name)."""
    return "a suite, SUITE[:SELECTION]: " + ", ".join(c.examples or n for n, c in suite_classes().items())


def suites_epilog() -> str:
    """`retovla --help`'s list of the registry's suites, each with what it is (`Suite.summary`)."""
    lines = [f"  {n:<10} {c.summary or c.title}" for n, c in suite_classes().items()]
    return "suites (--suite NAME[:SELECTION] of generate, evaluate, run, analyze):\n" + "\n".join(lines)


def suite_arguments(parser: argparse.ArgumentParser, default: str | None = "metaworld:spatial") -> None:
    """--suite, --tasks and --option: one spelling of a suite for every command (their help from the registry)."""
    shown = f" (default: {default})" if default else " (default: the preset's)"
    classes = suite_classes()
    tasks = "; ".join(f"{n}: {c.tasks_help}" for n, c in classes.items() if c.tasks_help)
    options = "; ".join(f"{n} {c.option_examples}" for n, c in classes.items() if c.option_examples)
    parser.add_argument("--suite", default=default, help=suite_help() + shown)
    parser.add_argument("--tasks", default=None, help=f"some of the suite's tasks ({tasks})")
    parser.add_argument(
        "--option", action="append", default=None, metavar="KEY=VALUE", help=f"a suite option, repeatable: {options}"
    )
