"""The ``mcd`` command: a thin dispatcher over one module per command.

Each command module in this package exposes ``add_parser(subparsers)``, which
registers its arguments and sets ``func(args) -> int``; the library code it
calls lives in ``validation.<command>`` and ``synth.generate``.
"""
from __future__ import annotations

import argparse
import importlib
import sys

#: Command modules, in the order ``mcd --help`` lists them.
COMMAND_MODULES = (
    "validation.cli.generate",
    "validation.cli.fit",
    "validation.cli.evaluate",
    "validation.cli.view",
    "validation.cli.bench",
    "validation.cli.stress",
    "validation.cli.regress",
    "validation.cli.demo",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mcd",
        description="MoCapDeform: monocular 3D human motion capture in deformable scenes.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise
            continue
        module.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:  # every write is atomic: a rerun resumes
        print(f"[mcd {args.command}] interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
