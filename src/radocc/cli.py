"""The ``radocc`` command line."""
from __future__ import annotations

import argparse
import sys

from radocc import __version__


def build_parser() -> argparse.ArgumentParser:
    """The ``radocc`` parser with every subcommand (each module's ``add_parser``)."""
    from radocc.commands import (ablate, demo, diagnose, export, prepare, pretrain, profile, render, segments, study,
                                 synth, train, vis)

    parser = argparse.ArgumentParser(prog="radocc", description=__doc__)
    parser.add_argument("--version", action="version", version=f"radocc {__version__}")
    sub = parser.add_subparsers(dest="command")
    for module in (ablate, demo, diagnose, export, prepare, pretrain, profile, render, segments, study, synth, train, vis):
        module.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from radocc._runtime import keep_freed_memory, quiet_lightning

    keep_freed_memory()
    quiet_lightning()
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as err:
        print(f"radocc {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
