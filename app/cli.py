"""`gassidy`: the headless command line. Sub-commands live in app/commands/."""
from __future__ import annotations

import argparse
import importlib
import sys

from app.commands import COMMAND_MODULES
from gassidy_core.errors import GassidyError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gassidy",
        description="Dynamic-scene RGB-D SLAM on 3D Gaussian Splatting (headless tools).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except GassidyError as exc:  # bad input: one clear line, no traceback
        print(f"gassidy {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `gassidy download --list | head`: the reader left, nothing is wrong
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
