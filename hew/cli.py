"""The ``hew`` command line. Each command registers itself in ``COMMANDS`` through
``_command``; its handler imports what it needs lazily so ``hew --help`` stays fast."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable

COMMANDS: dict[str, tuple[Callable[[argparse.ArgumentParser], None], str]] = {}


def _command(name: str, help_text: str):
    def register(add_arguments: Callable[[argparse.ArgumentParser], None]):
        COMMANDS[name] = (add_arguments, help_text)
        return add_arguments

    return register


def build_parser() -> argparse.ArgumentParser:
    from hew import __version__

    parser = argparse.ArgumentParser(
        prog="hew", description="Animatable 3D head avatars by deforming a template mesh."
    )
    parser.add_argument("--version", action="version", version=f"hew {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (add_arguments, help_text) in COMMANDS.items():
        add_arguments(sub.add_parser(name, help=help_text, description=help_text))
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return int(args.run(args) or 0)
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        # Errors hew raises on bad input carry a message meant for the user: no traceback.
        print(f"hew {args.command}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
