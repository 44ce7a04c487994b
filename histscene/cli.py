"""The ``histscene`` command line: a thin layer that parses arguments and calls one library function.

Each group of verbs lives in its own module exposing ``register(subparsers)``; that function adds its
sub-parsers and sets ``func`` on each to a callable taking the parsed arguments and returning an exit code.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from histscene import __version__
from histscene.errors import HistsceneError

# verb group -> module that registers it (a plain dict, in the order shown by --help)
COMMAND_MODULES: dict[str, str] = {
    "build": "histscene.build.commands",  # build, status, scenes
    "sources": "histscene.sources.commands",  # manifests, dataset-card
    "features": "histscene.features.commands",  # filter-targets, embed, weights
    "validation": "histscene.review.commands",  # validate-poses, review, table3
    "neural": "histscene.neural.commands",  # neural, render
    "evaluation": "histscene.evaluation.commands",  # eval, leaderboard, convert
    "baselines": "baselines.commands",  # baseline list / run
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="histscene",
        description="Build cross-temporal relocalisation datasets, score methods, run reference baselines.",
    )
    parser.add_argument("--version", action="version", version=f"histscene {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module_name in COMMAND_MODULES.values():
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as err:
            if err.name == module_name:  # that verb group is not installed in this build
                continue
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s" if args.verbose else "%(message)s",
    )
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    try:
        code = int(args.func(args) or 0)
        sys.stdout.flush()  # a closed pipe shows here, while the handler below can still answer it
        return code
    except BrokenPipeError:
        # the reader went away (`histscene scenes | head -1`): not an error; stop writing to the closed pipe
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except (HistsceneError, FileNotFoundError) as err:  # what the user can fix; anything else is a bug
        if args.verbose:
            raise
        print(f"histscene {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"histscene {args.command}: interrupted; finished work is kept, rerun to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
