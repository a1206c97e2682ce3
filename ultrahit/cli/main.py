"""``ultrahit`` command line. Each sub-command imports its heavy modules lazily."""
from __future__ import annotations

import argparse
import importlib
import sys

from .common import COMMANDS

#: The modules whose commands the parser offers, in the order ``ultrahit --help`` lists them.
COMMAND_MODULES = ("world", "scans", "pipeline")


class _DefaultsFormatter(argparse.HelpFormatter):
    """Help that states each option's default, unless its help already says it or it has none."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        d = action.default
        if ("default" in text or d is None or d is False or d == [] or d is argparse.SUPPRESS
                or not action.option_strings or action.nargs == 0):
            return text
        return f"{text} (default: %(default)s)" if text else "default: %(default)s"


def build_parser() -> argparse.ArgumentParser:
    for name in COMMAND_MODULES:
        importlib.import_module(f".{name}", __package__)  # registers its commands
    parser = argparse.ArgumentParser(prog="ultrahit", description=__doc__)
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (help_, build, _) in COMMANDS.items():
        build(sub.add_parser(name, help=help_, description=help_, formatter_class=_DefaultsFormatter))
    return parser


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("ultrahit")
    except PackageNotFoundError:
        return "(not installed)"


#: How to continue each long command after Ctrl-C (what it has saved is kept in every case).
RESUME_HINTS = {
    "generate": "run the same command again to continue where it stopped",
    "views": "run the same command again to continue where it stopped",
    "table1": "run the same command again to continue where it stopped",
    "dagger": "run the same command again to continue where it stopped",
    "stop-refit": "run the same command again to continue where it stopped",
    "train": "add --resume to the same command to continue from the last checkpoints",
    "pretrain": "add --resume to the same command to continue from the last checkpoint",
}


def interrupted_line(command: str) -> str:
    """The one line ``ultrahit COMMAND`` prints when Ctrl-C stops it."""
    hint = RESUME_HINTS.get(command)
    return f"ultrahit {command}: interrupted" + (f"; what was saved is kept: {hint}" if hint else "")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return COMMANDS[args.command][2](args)
    except KeyboardInterrupt:
        # Ctrl-C is how people stop a long run: a traceback would read as a crash.
        print(f"\n{interrupted_line(args.command)}", file=sys.stderr)
        return 130
    except (ValueError, OSError) as e:  # bad input (or a path that cannot be written): a message, not a traceback
        print(f"ultrahit {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
