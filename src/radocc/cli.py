"""The ``radocc`` command line."""
from __future__ import annotations

import argparse
import sys

from radocc import __version__


def main(argv: list[str] | None = None) -> int:
    from radocc._runtime import keep_freed_memory

    keep_freed_memory()
    parser = argparse.ArgumentParser(prog="radocc", description=__doc__)
    parser.add_argument("--version", action="version", version=f"radocc {__version__}")
    sub = parser.add_subparsers(dest="command")
    from radocc.commands import ablate as ablate_cmd
    from radocc.commands import demo as demo_cmd
    from radocc.commands import diagnose as diagnose_cmd
    from radocc.commands import export as export_cmd
    from radocc.commands import prepare as prepare_cmd
    from radocc.commands import profile as profile_cmd
    from radocc.commands import render as render_cmd
    from radocc.commands import segments as segments_cmd
    from radocc.commands import synth as synth_cmd
    from radocc.commands import train as train_cmd
    from radocc.commands import vis as vis_cmd

    ablate_cmd.add_parser(sub)
    demo_cmd.add_parser(sub)
    diagnose_cmd.add_parser(sub)
    export_cmd.add_parser(sub)
    prepare_cmd.add_parser(sub)
    profile_cmd.add_parser(sub)
    render_cmd.add_parser(sub)
    segments_cmd.add_parser(sub)
    synth_cmd.add_parser(sub)
    train_cmd.add_parser(sub)
    vis_cmd.add_parser(sub)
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
