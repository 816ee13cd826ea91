"""The ``torquematch`` command: one entry point, one subcommand per job.

Each subcommand lives beside the code it drives, in a module exposing
``COMMANDS = {name: (help, add_arguments, run)}`` where ``add_arguments``
fills an ``argparse`` parser and ``run(args) -> int`` returns the exit code.
Modules are imported only when needed so that ``--help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import os
import sys

from ..index.errors import TorquematchError

# Our matrices are small (30-D features, 16 segments): a BLAS thread pool only
# adds contention, measured ~10x slower CCA on 2 shared cores. Set before numpy
# loads; a user's own setting wins.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

# (module, [subcommands]) in the order they appear in --help.
_COMMAND_MODULES = [
    ("torquematch.index.cli_motion", ["inspect", "fk"]),
    ("torquematch.index.cli_dynamics", ["dynamics", "features"]),
    ("torquematch.index.cli_index", ["build", "add", "remove", "query", "eval"]),
    ("torquematch.stream.cli_stream", ["serve", "replay", "listen", "demo"]),
    ("torquematch.stream.cli_view", ["view", "plot"]),
]


def _load_commands() -> dict:
    commands = {}
    for module_name, _ in _COMMAND_MODULES:
        commands.update(importlib.import_module(module_name).COMMANDS)
    return commands


def version() -> str:
    """The installed distribution's version ("unknown" when run from an uninstalled tree)."""
    try:
        return importlib.metadata.version("torquematch")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="torquematch",
        description="Recognize human motion while it is captured, from joint-torque features.",
    )
    parser.add_argument("--version", action="version", version=f"torquematch {version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (help_text, add_arguments, run) in _load_commands().items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        add_arguments(p)
        p.set_defaults(_run=run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        return 130
    except (TorquematchError, FileNotFoundError, IsADirectoryError, PermissionError) as exc:
        # User-facing failures (bad files, bad options) end in one clear line;
        # anything else is a bug and keeps its traceback.
        print(f"torquematch {args.command}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
