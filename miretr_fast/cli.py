"""The ``miretr-fast`` command line.

Each subcommand is a module of :mod:`miretr_fast.commands` exposing ``register(subparsers)``, which adds its
parser and sets ``func`` (called with the parsed args, returns an exit code). Modules are discovered, so a
new command is a new file.
"""
from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

import miretr_fast.commands as commands


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="miretr-fast", description="Fast multi-instance point cloud registration.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for m in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        if not m.name.startswith("_"):
            importlib.import_module(f"{commands.__name__}.{m.name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, TypeError, FileNotFoundError) as e:
        print(f"miretr-fast {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
