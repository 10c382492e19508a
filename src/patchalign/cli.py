"""The ``patchalign`` command line: one sub-command per job.

Each job lives in its own module and registers its sub-command(s) through a
``register(subparsers)`` function; this file only wires them together.  The
modules keep their heavy imports (torch models, simulators) inside the
functions they run, so ``patchalign --help`` is fast and works without any
simulator installed.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

# Modules that contribute sub-commands, in the order ``--help`` lists them.
_COMMAND_MODULES = (
    "patchalign.apps.collect",  # collect metaworld
    "patchalign.apps.convert",  # convert rlbench-packaged | rlbench-raw | calvin
    "patchalign.apps.train",  # train, cache-features
    "patchalign.apps.evaluate",  # eval
    "patchalign.apps.ablate",  # ablate
    "patchalign.apps.curve",  # curve
    "patchalign.apps.failures",  # failures
    "patchalign.apps.viz",  # viz
    "patchalign.apps.bench",  # bench
    "patchalign.apps.demo",  # demo
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="patchalign",
        description="PatchAlign: a 3D diffusion policy with patch-level semantic-geometric alignment.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            # Only tolerate the module itself being absent, never a broken import inside it.
            if exc.name != name:
                raise
            continue
        module.register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # Our own messages at INFO; third-party libraries (open_clip logs to the root logger) at WARNING.
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("patchalign").setLevel(logging.DEBUG if args.verbose else logging.INFO)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    result = args.func(args)
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
