"""The `panotaichi` command: one entry point, one module per subcommand in panotaichi/commands/.

A command module defines `add_parser(subparsers)`, which registers its parser and sets
`func=run`. User errors (panotaichi.errors.UserError) print one line and exit non-zero with no
traceback; Ctrl-C exits with 130.
"""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import signal
import sys

import panotaichi.commands as commands
from panotaichi import __version__
from panotaichi.errors import UserError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="panotaichi",
        description="Online panoptic RGB-D Gaussian SLAM (PanoSLAM) on Taichi splatting kernels.",
    )
    parser.add_argument("--version", action="version", version=f"panotaichi {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for mod in sorted(m.name for m in pkgutil.iter_modules(commands.__path__)):
        if not mod.startswith("_"):
            importlib.import_module(f"{commands.__name__}.{mod}").add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UserError as e:
        print(f"panotaichi {args.command}: error: {e}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print(f"panotaichi {args.command}: interrupted", file=sys.stderr)
        return 130


def entry() -> int:
    """The `panotaichi` command: main(), then deaf to Ctrl-C and SIGTERM while the interpreter
    shuts down (a signal then would interrupt the native libraries' exit handlers and abort)."""
    code = main()
    for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(s, signal.SIG_IGN)
    recorder = sys.modules.get("panotaichi.record.rerun_recorder")
    if recorder is not None and recorder.STUCK.is_set():  # rerun's exit handlers would wait on it forever
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


if __name__ == "__main__":
    raise SystemExit(entry())
