"""The ``mcd`` command: a thin dispatcher over one module per command.

Each command module in this package exposes ``add_parser(subparsers)``, which
registers its arguments and sets ``func(args) -> int``; the library code it
calls lives in ``validation.<command>`` and ``synth.generate``.
"""
from __future__ import annotations

import argparse
import importlib
import sys
import warnings

#: Command modules, in the order ``mcd --help`` lists them.
COMMAND_MODULES = (
    "validation.cli.generate",
    "validation.cli.fit",
    "validation.cli.evaluate",
    "validation.cli.export",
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


def _format_warning(message, category, filename, lineno, line=None) -> str:
    """One line per warning, as the commands' own messages (not Python's file:line form)."""
    return f"[mcd] warning ({category.__name__}): {message}\n"


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    previous, warnings.formatwarning = warnings.formatwarning, _format_warning
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:  # every write is atomic: a rerun resumes
        print(f"[mcd {args.command}] interrupted", file=sys.stderr)
        return 130
    except OSError as exc:  # a folder that cannot be written (read-only, under a file, disk full)
        where = exc.filename if exc.filename is not None else "(file system)"
        print(f"[mcd {args.command}] {where}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    finally:
        warnings.formatwarning = previous


if __name__ == "__main__":
    sys.exit(main())
