"""The ``uwb2mav`` command: argparse subcommands, each in its own module.

Exit codes (documented in the README):

====  =====================================================================
0     success
1     internal error: a bug in uwb2mav (the only case that prints a traceback)
2     usage: a bad option or option value, a missing config, an output that exists
3     bad input file: a config, network, mission, calibration, recording or log that
      cannot be read or does not follow its format (one line names file, line/key, value)
4     runtime failure: a run that started but failed (a mission failed or was aborted, a
      device or link could not be opened, a scan read no device); a bridge whose vehicles
      send no HEARTBEAT keeps running and warns (exit 0 at its end)
130   interrupted by Ctrl-C before a clean stop
====  =====================================================================

Options every subcommand takes, before or after its name: ``-v``/``-vv`` (info/debug),
``-q`` (errors only, no progress lines), ``--log-file FILE``, ``--strict`` (a bad record in a
data file is fatal), ``--max-line-bytes N`` and ``--version``.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import math
import platform
import sys
import traceback
from collections.abc import Callable
from typing import Any

from formations.errors import FormationError
from uwb2mav import __version__
from uwb2mav import errors as _errors
from uwb2mav.errors import TransportError, UsageError, Uwb2MavError

COMMANDS = ("scan", "record", "inspect", "calibrate", "run", "replay", "monitor", "report", "demo")
"""Subcommand names; each is ``uwb2mav.commands.<name>`` with ``add_parser`` and ``run`` (and optionally
``check_args(args)``, called before ``run`` to refuse bad combinations as usage errors)."""

EXIT_OK, EXIT_BUG, EXIT_USAGE, EXIT_INPUT, EXIT_RUNTIME, EXIT_INTERRUPTED = 0, 1, 2, 3, 4, 130

BUG_REPORT = ("this is a bug in uwb2mav, not a problem with your input; please report it on the project's "
              "issue tracker with the command line and everything above")

LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the worked examples' layout and appends every meaningful default to its option's help."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if ("%(default)" in text or default in (None, False, argparse.SUPPRESS) or not action.option_strings
                or isinstance(action, (argparse._CountAction, argparse._VersionAction)) or default == []):
            return text
        return f"{text} (default: %(default)s)"


# --- argument types: each refuses with a message argparse turns into a usage error --------------------
def positive_float(text: str) -> float:
    """A finite number > 0 (seconds, speeds, rates)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a finite positive number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a finite positive number, got {text!r}")
    return value


def seconds(text: str) -> float:
    """A duration in seconds: finite and > 0."""
    try:
        return positive_float(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected a duration in seconds, finite and > 0, got {text!r}") from None


def speed(text: str) -> str:
    """``max`` or a finite positive factor of real time (kept as text for source specs)."""
    if text == "max":
        return text
    try:
        positive_float(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected 'max' or a finite positive factor of real time (1 = real "
                                         f"time), got {text!r}") from None
    return text


def int_in(lo: int, hi: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = lo - 1
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"expected an integer {lo}..{hi}, got {text!r}")
        return value

    parse.__name__ = f"integer {lo}..{hi}"
    return parse


def check_output(path: str, force: bool, option: str) -> None:
    """Refuse (UsageError) an output file that exists without ``--force``, a directory, or a file in a
    directory that does not exist, before anything starts."""
    from pathlib import Path

    out = Path(path)
    if out.is_dir():
        raise UsageError(f"{option} {path}: expected a file name, got a directory")
    if not out.parent.is_dir():
        raise UsageError(f"{option} {path}: the directory {out.parent} does not exist")
    if out.exists() and not force:
        raise UsageError(f"{option} {path}: the file exists; pass --force to overwrite it")


# --- options every parser takes ------------------------------------------------------------------------
class _Count(argparse.Action):
    """``-v`` counted into ``dest`` whether it comes before or after the subcommand."""

    def __init__(self, option_strings: list[str], dest: str, **kwargs: Any) -> None:
        super().__init__(option_strings, dest, nargs=0, **kwargs)

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        current = getattr(namespace, self.dest, 0)
        setattr(namespace, self.dest, (0 if current in (None, argparse.SUPPRESS) else current) + 1)


def add_common(p: argparse.ArgumentParser, top: bool) -> None:
    """The shared options; on subparsers their defaults are suppressed so the top level's stand."""
    d = (lambda v: v) if top else (lambda v: argparse.SUPPRESS)
    g = p.add_argument_group("common options (before or after the subcommand)")
    g.add_argument("--version", action="version", version=f"uwb2mav {__version__}")
    g.add_argument("-v", "--verbose", action=_Count, dest="verbose" if top else "verbose_sub", default=d(0),
                   help="more log output (-v: info, -vv: debug)")
    has_quiet = "--quiet" in p._option_string_actions
    if has_quiet:
        for action in p._actions:
            if action.dest == "quiet":
                action.default = argparse.SUPPRESS
        g.add_argument("-q", dest="quiet", action="store_true", default=d(False), help="same as --quiet")
    else:
        g.add_argument("-q", "--quiet", dest="quiet", action="store_true", default=d(False),
                       help="errors only: no warnings, no progress lines")
    g.add_argument("--log-file", default=d(None), metavar="FILE",
                   help="also write the log to FILE (info level, debug with -vv)")
    g.add_argument("--strict", action="store_true", default=d(False),
                   help="a bad record in a data file (range log, recording) is fatal instead of skipped and counted")
    g.add_argument("--max-line-bytes", type=int_in(256, 2**30), default=d(65536), metavar="N",
                   help="longest line read from a data file; longer lines are skipped as bad records")


TOP_OPTIONS_WITH_VALUES = ("--log-file", "--max-line-bytes")


def command_of(argv: list[str]) -> str | None:
    """The subcommand named in ``argv`` (skipping the values of the common options), or None."""
    skip = False
    for token in argv:
        if skip:
            skip = False
            continue
        if token in TOP_OPTIONS_WITH_VALUES:
            skip = True
        elif token == "--":
            return None
        elif token in COMMANDS:
            return token
        elif not token.startswith("-"):
            return None
    return None


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The whole command line; with ``only``, just that subcommand's module is imported (the
    others are placeholders), so a command starts without loading what it does not use."""
    parser = argparse.ArgumentParser(
        prog="uwb2mav",
        description="Relative UWB localization of DWM1001 nodes over BLE, bridged to MAVLink.",
        epilog="example:\n  uwb2mav record --network examples/paper-square.toml --out session.jsonl --duration 60\n\n"
               "exit codes: 0 ok, 1 internal error (a bug), 2 usage, 3 bad input file, 4 runtime failure",
        formatter_class=HelpFormatter,
    )
    add_common(parser, top=True)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        if only is not None and name != only:
            sub.add_parser(name)
            continue
        module = importlib.import_module(f"uwb2mav.commands.{name}")
        p = module.add_parser(sub)
        add_common(p, top=False)
        p.set_defaults(_run=module.run, _check=getattr(module, "check_args", None))
    return parser


def example_parser(sub: argparse._SubParsersAction, name: str, help: str, example: str) -> argparse.ArgumentParser:
    """A subcommand parser whose --help ends with a worked example."""
    return sub.add_parser(
        name, help=help, description=help, epilog=f"example:\n  {example}", formatter_class=HelpFormatter,
    )


def setup_logging(args: argparse.Namespace) -> None:
    verbose = args.verbose + getattr(args, "verbose_sub", 0)
    # -q silences warnings unless -v asks for more (a subcommand's --quiet only drops its live output)
    level = logging.ERROR if args.quiet and not verbose else logging.WARNING - 10 * min(verbose, 2)
    root = logging.getLogger()
    for handler in list(root.handlers):
        if getattr(handler, "_uwb2mav", False):  # ours from an earlier main() in this process
            root.removeHandler(handler)
            handler.close()
    if not root.handlers:  # as logging.basicConfig: an embedding program's (or pytest's) handlers stay in charge
        console = logging.StreamHandler(sys.stderr)
        console._uwb2mav = True  # type: ignore[attr-defined]
        console.setLevel(level)
        console.setFormatter(logging.Formatter(LOG_FORMAT))
        root.addHandler(console)
    lowest = level
    if args.log_file:
        try:
            handler = logging.FileHandler(args.log_file, encoding="utf-8")
        except OSError as exc:
            raise UsageError(f"--log-file {args.log_file}: cannot open for appending ({exc.strerror or exc})") from None
        file_level = min(level, logging.INFO)
        handler._uwb2mav = True  # type: ignore[attr-defined]
        handler.setLevel(file_level)
        handler.setFormatter(logging.Formatter(LOG_FORMAT))
        root.addHandler(handler)
        lowest = min(lowest, file_level)
    root.setLevel(lowest)
    if verbose < 2:
        logging.getLogger("pygatt").setLevel(logging.WARNING)


def exit_code(exc: BaseException) -> int:
    """The documented exit code of a project exception."""
    runtime: tuple[type[BaseException], ...] = (_errors.RuntimeFailure, TransportError)
    mission = getattr(_errors, "MissionError", None)
    if isinstance(mission, type):
        runtime += (mission,)
    if isinstance(exc, UsageError):
        return EXIT_USAGE
    if isinstance(exc, runtime):
        return EXIT_RUNTIME
    return EXIT_INPUT


def os_error_line(exc: OSError) -> tuple[str, int]:
    """One line for an OS error that escaped a loader: the file, what happened, the exit code."""
    what = exc.strerror or exc.__class__.__name__
    if exc.filename is not None:
        return f"{exc.filename}: {what}", EXIT_INPUT
    return f"{what} ({exc})", EXIT_RUNTIME


def ble_backend_error(exc: BaseException) -> bool:
    """A pygatt error (no dongle, adapter down, device gone): a device failure, not a bug of ours."""
    module = sys.modules.get("pygatt.exceptions")
    return module is not None and isinstance(exc, module.BLEError)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser(command_of(argv))
    args = parser.parse_args(argv)
    args.quiet = bool(getattr(args, "quiet", False))
    prefix = f"uwb2mav {args.command}: error:"
    try:
        setup_logging(args)
        from uwb2mav.io import baddata

        baddata.configure(strict=args.strict, max_line_bytes=args.max_line_bytes)
        if args._check is not None:
            args._check(args)
        code = int(args._run(args) or 0)
        sys.stdout.flush()  # a closed pipe shows here, not at interpreter exit
        return code
    except (Uwb2MavError, FormationError) as exc:
        print(f"{prefix} {exc}", file=sys.stderr)
        return exit_code(exc)
    except BrokenPipeError:
        # the reader of our output went away (``uwb2mav inspect s.jsonl | head``): not an error
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_OK
    except OSError as exc:
        line, code = os_error_line(exc)
        print(f"{prefix} {line}", file=sys.stderr)
        return code
    except UnicodeDecodeError as exc:
        print(f"{prefix} a file is not UTF-8 text ({exc.reason} at byte {exc.start})", file=sys.stderr)
        return EXIT_INPUT
    except KeyboardInterrupt:
        print(f"uwb2mav {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as exc:  # noqa: BLE001 - the one place a traceback is right: a bug
        if ble_backend_error(exc):
            print(f"{prefix} BLE backend: {exc} (is the adapter or dongle plugged in, and the port right?)",
                  file=sys.stderr)
            return EXIT_RUNTIME
        traceback.print_exc()
        print(f"uwb2mav {args.command}: internal error (uwb2mav {__version__}, Python {platform.python_version()}): "
              f"{BUG_REPORT}", file=sys.stderr)
        return EXIT_BUG


if __name__ == "__main__":
    sys.exit(main())
