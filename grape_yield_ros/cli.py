"""The ``grape-yield`` command: one console script, one module per subcommand.

Each subcommand lives in :mod:`grape_yield_ros.commands` as a module with
``NAME``, ``HELP``, ``add_arguments(parser)`` and ``run(args) -> int``. Modules
import their heavy dependencies inside ``run`` so that ``grape-yield --help`` is fast.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from .allocator import keep_frame_buffers
from .errors import GrapeYieldError

#: Subcommand modules under grape_yield_ros.commands, in help order.
COMMANDS = (
    "simulate",
    "calibrate",
    "import_note10",
    "process",
    "detect",
    "train_autoencoder",
    "make_dataset",
    "train_yolo",
    "quantize_yolo",
    "bench",
    "params",
    "evaluate",
    "robustness",
    "graph",
    "replay",
    "batch",
)


def _load_commands():
    mods = []
    for name in COMMANDS:
        try:
            mods.append(importlib.import_module(f".commands.{name}", __package__))
        except ModuleNotFoundError as exc:
            if exc.name and exc.name.endswith(f"commands.{name}"):
                continue  # subcommand not built yet
            raise
    return mods


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="grape-yield", description="Grape yield from a colour camera plus a "
                                     "ToF depth camera: simulate, import, process and score bags; benchmarks.")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for mod in _load_commands():
        p = sub.add_parser(mod.NAME, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    keep_frame_buffers()
    try:
        return int(args._run(args) or 0)
    except GrapeYieldError as exc:
        logging.getLogger("grape-yield").error("%s", exc)
        return 2
    except OSError as exc:    # an output directory that cannot be made or written, a full disk
        logging.getLogger("grape-yield").error("%s", exc)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
