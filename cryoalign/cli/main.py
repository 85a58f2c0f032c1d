"""``cryoalign``: the command-line entry point (explicit list of sub-commands)."""

from __future__ import annotations

import argparse
import sys

from cryoalign import __version__
from cryoalign.cli import (
    abinitio,
    classify2d,
    classify3d,
    demo,
    evaluate,
    expand,
    fsc,
    hand,
    info,
    mask,
    postprocess,
    reconstruct,
    refine,
    select,
    simulate,
    sta,
    workflow,
)

COMMANDS = {"simulate": simulate, "reconstruct": reconstruct, "abinitio": abinitio, "refine": refine,
            "sta": sta, "mask": mask, "postprocess": postprocess,
            "evaluate": evaluate, "expand": expand, "fsc": fsc, "hand": hand, "info": info,
            "select": select, "workflow": workflow, "demo": demo, "classify3d": classify3d,
            "classify2d": classify2d}


def _add_output_options(parser: argparse.ArgumentParser, default=None) -> None:
    """``--quiet`` / ``--verbose``, accepted before or after the sub-command."""
    g = parser.add_mutually_exclusive_group()
    g.add_argument("-q", "--quiet", action="store_true", default=default,
                   help="no progress bars")
    g.add_argument("-v", "--verbose", action="store_true", default=default,
                   help="log lines (a run's run.log among them) to stderr as they are written")


def _nested_parsers(parser: argparse.ArgumentParser) -> list[argparse.ArgumentParser]:
    """The sub-sub-command parsers of ``parser`` (``simulate spa``, ``workflow run``)."""
    return [q for a in parser._actions if isinstance(a, argparse._SubParsersAction)
            for q in a.choices.values()]


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The argument parser with every sub-command registered and (``only=None``) all their
    arguments; with ``only``, the arguments of that sub-command alone (``""``: none), so
    that ``cryoalign --help`` and one command's run import nothing the others need."""
    parser = argparse.ArgumentParser(prog="cryoalign", description=__doc__.split("\n")[0])
    parser.add_argument("--version", action="version", version=f"cryoalign {__version__}")
    _add_output_options(parser, default=False)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, module in COMMANDS.items():
        doc = module.__doc__ or ""
        p = sub.add_parser(name, help=doc.split("\n")[0], description=doc,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        if only is None or only == name:
            module.add_args(p)
        for q in [p] + _nested_parsers(p):
            _add_output_options(q, default=argparse.SUPPRESS)
        p.set_defaults(func=module.main)
    return parser


def _command_in(argv: list[str]) -> str:
    """The sub-command ``argv`` names: its first word that is not an option (the global
    options take no value), if that is a command; else ``""``."""
    first = next((a for a in argv if not a.startswith("-")), "")
    return first if first in COMMANDS else ""


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` and run the sub-command. Bad input (:class:`~cryoalign.errors.InputError`,
    or an argument argparse refuses) exits with status 2 and a message; any other exception
    is a bug and propagates with its traceback (exit status 1)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(only=_command_in(argv))
    args = parser.parse_args(argv)
    if args.quiet and args.verbose:
        parser.error("--quiet and --verbose exclude each other")
    from cryoalign.cli.common import configure_output
    configure_output(args.quiet, args.verbose)
    from cryoalign.errors import InputError
    try:
        return int(args.func(args) or 0)
    except InputError as err:        # the user's input; anything else is a bug: a traceback
        print(f"cryoalign {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
