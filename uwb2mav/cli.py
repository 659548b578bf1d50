"""The ``uwb2mav`` command: argparse subcommands, each in its own module."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from formations.errors import FormationError
from uwb2mav import __version__
from uwb2mav.errors import Uwb2MavError

COMMANDS = ("scan", "record", "inspect", "calibrate", "run", "replay", "monitor", "report", "demo")
"""Subcommand names; each is ``uwb2mav.commands.<name>`` with ``add_parser`` and ``run``."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="uwb2mav",
        description="Relative UWB localization of DWM1001 nodes over BLE, bridged to MAVLink.",
        epilog="example:\n  uwb2mav record --network examples/paper-square.toml --out session.jsonl --duration 60",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"uwb2mav {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv: debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        module = importlib.import_module(f"uwb2mav.commands.{name}")
        p = module.add_parser(sub)
        p.set_defaults(_run=module.run)
    return parser


def example_parser(sub: argparse._SubParsersAction, name: str, help: str, example: str) -> argparse.ArgumentParser:
    """A subcommand parser whose --help ends with a worked example."""
    return sub.add_parser(
        name, help=help, description=help, epilog=f"example:\n  {example}",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.verbose < 2:
        logging.getLogger("pygatt").setLevel(logging.WARNING)
    try:
        return int(args._run(args) or 0)
    except (Uwb2MavError, FormationError) as exc:
        print(f"uwb2mav {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
