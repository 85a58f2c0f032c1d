"""``cryoalign``: the command-line entry point (explicit list of sub-commands)."""

from __future__ import annotations

import argparse
import sys

from cryoalign import __version__
from cryoalign.cli import demo, evaluate, fsc, reconstruct, refine, simulate, sta

COMMANDS = {"simulate": simulate, "reconstruct": reconstruct, "refine": refine, "sta": sta,
            "evaluate": evaluate, "fsc": fsc,
            "demo": demo}


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser with every sub-command registered."""
    parser = argparse.ArgumentParser(prog="cryoalign", description=__doc__.split("\n")[0])
    parser.add_argument("--version", action="version", version=f"cryoalign {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, module in COMMANDS.items():
        doc = module.__doc__ or ""
        p = sub.add_parser(name, help=doc.split("\n")[0], description=doc,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        module.add_args(p)
        p.set_defaults(func=module.main)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` and run the sub-command; bad input exits with status 2 and a message."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as err:     # InputError is a ValueError
        print(f"cryoalign {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
