"""``patchalign convert``: benchmark data -> an episode store.

Sub-commands::

    patchalign convert rlbench-packaged SRC --out STORE [--cameras front] [--instructions FILE] [--tasks ...]
    patchalign convert rlbench-raw      SRC --out STORE [--cameras front] [--image-size H W] [--tasks ...]
    patchalign convert calvin           SRC --out STORE [--tasks ...] [--demos-per-task 150] [--split training]

The top-level CLI (``patchalign.cli``) calls :func:`register`; the converters
are imported only when a sub-command runs, so ``patchalign --help`` stays fast.
"""

from __future__ import annotations

import argparse
import logging
from typing import Any

logger = logging.getLogger(__name__)


def register(subparsers: Any) -> None:
    """Add ``convert`` and its sub-commands to the top-level parser."""
    convert = subparsers.add_parser(
        "convert",
        help="convert RLBench / CALVIN data into an episode store",
        description="Convert a benchmark's own data format into a patchalign episode store.",
    )
    formats = convert.add_subparsers(dest="convert_format", metavar="FORMAT")
    convert.set_defaults(func=lambda args: convert.print_help() or 2)
    _add_rlbench_packaged(formats)
    _add_rlbench_raw(formats)
    _add_calvin(formats)


def _add_common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("src", help="the source data folder")
    parser.add_argument("--out", required=True, help="the episode store to create")
    parser.add_argument("--append", action="store_true", help="add to an existing store instead of failing")
    parser.add_argument("--tasks", nargs="+", default=None, metavar="TASK", help="only these tasks")


def _add_rlbench_packaged(formats: Any) -> None:
    parser = formats.add_parser(
        "rlbench-packaged",
        help="3D Diffuser Actor's packaged RLBench demos (ROOT/{train,val}/{task}+{var}/ep{N}.dat)",
    )
    _add_common(parser)
    parser.add_argument("--cameras", nargs="+", default=["front"], help="cameras to keep (default: front)")
    parser.add_argument(
        "--instructions",
        default=None,
        help="instruction source: raw RLBench folder (variation_descriptions.pkl), .json, .txt, or 3DDA's feature .pkl",
    )
    parser.add_argument("--split", default="train", help="split folder under SRC (default: train)")
    parser.add_argument(
        "--quaternion-order", choices=("xyzw", "wxyz"), default="xyzw", help="order of the stored quaternions (RLBench: xyzw)"
    )
    parser.set_defaults(func=_run_rlbench_packaged)


def _add_rlbench_raw(formats: Any) -> None:
    parser = formats.add_parser("rlbench-raw", help="raw RLBench demos ({task}/variation{V}/episodes/episode{N})")
    _add_common(parser)
    parser.add_argument("--cameras", nargs="+", default=["front"], help="cameras to keep (default: front)")
    parser.add_argument("--image-size", nargs=2, type=int, default=None, metavar=("H", "W"), help="resize images")
    parser.add_argument("--instructions", default=None, help="fallback instruction source (see rlbench-packaged)")
    parser.add_argument("--quaternion-order", choices=("xyzw", "wxyz"), default="xyzw")
    parser.set_defaults(func=_run_rlbench_raw)


def _add_calvin(formats: Any) -> None:
    parser = formats.add_parser("calvin", help="the CALVIN data set (per-frame .npz + lang_annotations)")
    _add_common(parser)
    parser.add_argument("--demos-per-task", type=int, default=150, help="segments per task (default: 150; 0 = all)")
    parser.add_argument("--split", default="training", help="training or validation (default: training)")
    parser.set_defaults(func=_run_calvin)


def _report(summary: Any) -> int:
    for task, count in sorted(summary.per_task.items()):
        print(f"{task}: {count} episodes")
    print(f"wrote {summary.episodes} episodes to {summary.store_path}")
    for warning in summary.warnings:
        print(f"warning: {warning}")
    return 0


def _run_rlbench_packaged(args: argparse.Namespace) -> int:
    from patchalign.envs.rlbench.packaged import convert_rlbench_packaged

    return _report(
        convert_rlbench_packaged(
            args.src,
            args.out,
            cameras=tuple(args.cameras),
            instructions=args.instructions,
            tasks=args.tasks,
            split=args.split,
            quaternion_order=args.quaternion_order,
            append=args.append,
        )
    )


def _run_rlbench_raw(args: argparse.Namespace) -> int:
    from patchalign.envs.rlbench.raw import convert_rlbench_raw

    return _report(
        convert_rlbench_raw(
            args.src,
            args.out,
            cameras=tuple(args.cameras),
            image_size=tuple(args.image_size) if args.image_size else None,
            tasks=args.tasks,
            instructions=args.instructions,
            quaternion_order=args.quaternion_order,
            append=args.append,
        )
    )


def _run_calvin(args: argparse.Namespace) -> int:
    from patchalign.envs.calvin.format import PAPER_TASKS, convert_calvin

    return _report(
        convert_calvin(
            args.src,
            args.out,
            tasks=args.tasks or PAPER_TASKS,
            demos_per_task=args.demos_per_task or None,
            split=args.split,
            append=args.append,
        )
    )
