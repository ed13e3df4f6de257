"""The ``wiltfit`` command line.

Each subcommand lives in its own module here and exposes ``register(subparsers)``, which adds its
parser and sets ``func(args) -> int``. Heavy imports (JAX, OpenCV) happen inside ``func`` so that
``wiltfit --help`` is instant. A :class:`wiltfit.WiltfitError` becomes one line on stderr and exit
status 2; anything else is a bug and shows its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from .._errors import WiltfitError

# Subcommand modules, in the order `wiltfit --help` lists them.
_COMMANDS = ["_demo", "_fit", "_batch", "_report", "_synth", "_animate"]

log = logging.getLogger("wiltfit")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="wiltfit",
        description=(
            "Turn photographs of wilting leaves into 3D leaf shapes and traits, with the "
            "venation-skeleton model of Lu, Zhao & Guo (2009). Units: cm, degrees; +Z up."
        ),
    )
    from .. import __version__

    parser.add_argument("--version", action="version", version=f"wiltfit {__version__}")
    verbosity = parser.add_mutually_exclusive_group()
    verbosity.add_argument("-q", "--quiet", action="store_true", help="print only errors")
    verbosity.add_argument("-v", "--verbose", action="store_true", help="print solver details")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _COMMANDS:
        try:
            mod = importlib.import_module(f"{__name__}.{name}")
        except ModuleNotFoundError as e:  # a subcommand not yet built in this checkout
            if e.name != f"{__name__}.{name}":
                raise
            continue
        mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    level = logging.ERROR if args.quiet else (logging.DEBUG if args.verbose else logging.INFO)
    logging.basicConfig(level=level, format="%(message)s", stream=sys.stderr)
    try:
        return int(args.func(args) or 0)
    except WiltfitError as e:
        msg = " ".join(str(e).split())
        print(f"wiltfit {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"wiltfit {args.command}: interrupted", file=sys.stderr)
        return 130


#: Commands that start no processes of their own: once they have returned, every output is
#: written and closed, and the program leaves without the second or so that tearing down JAX
#: and XLA at exit takes.
_QUICK_EXIT = {"fit", "demo"}


def run() -> None:  # pragma: no cover -- the ``wiltfit`` program; tests call main()
    """``wiltfit`` as a program: :func:`main`, then exit with its status."""
    import os

    argv = sys.argv[1:]
    rc = main(argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    if command in _QUICK_EXIT:
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(rc)
    sys.exit(rc)


if __name__ == "__main__":  # pragma: no cover
    run()
