"""``patchalign collect metaworld | calvin``: scripted-expert demonstrations into an episode store.

Examples::

    patchalign collect metaworld --tasks medium --demos 10 --camera corner2_dp3 \\
        --image-size 128 --out data/metaworld_medium --seed 0
    patchalign collect calvin --tasks paper --demos 50 --split-config splits/D --out data/calvin_six

Re-running the same command after an interruption continues where it
stopped (see :mod:`.collect`). Heavy imports (metaworld, mujoco, torch)
happen inside :func:`run_collect`, so ``patchalign --help`` stays fast.
"""

from __future__ import annotations

import argparse
import functools
import json
import logging
from pathlib import Path
from typing import Any

from patchalign.atomic import write_text_atomic
from patchalign.envs.metaworld.defaults import ACTION_TARGETS, DEFAULT_ACTION_TARGET, DEFAULT_CAMERAS, DEFAULT_IMAGE_SIZE

logger = logging.getLogger(__name__)


def register(subparsers: Any) -> None:
    """Add ``collect`` with its ``metaworld`` sub-command."""
    collect = subparsers.add_parser(
        "collect",
        help="record demonstrations in a simulator",
        description="Record demonstrations in a simulator into an episode store.",
    )
    benchmarks = collect.add_subparsers(dest="benchmark", metavar="BENCHMARK")
    collect.set_defaults(func=functools.partial(_print_help, collect))
    mw = benchmarks.add_parser(
        "metaworld",
        help="Meta-World v3 scripted-expert demos",
        description=(
            "Run Meta-World's scripted experts with fresh, reproducible object layouts per episode "
            "and keep the successful episodes (rgb, depth, workspace-cropped point cloud, proprio, "
            "8-d pose targets, raw actions, cameras). Resumable: re-run to continue."
        ),
    )
    mw.add_argument("--tasks", required=True, type=_task_list,
                    help="comma-separated v3 task names, or 'medium' / 'all'")
    mw.add_argument("--demos", type=int, default=10, help="successful demos per task (default 10)")
    mw.add_argument("--camera", default=None, help=f"one camera (default {','.join(DEFAULT_CAMERAS)})")
    mw.add_argument("--cameras", default=None, help="several cameras, comma-separated, e.g. corner2,topview")
    mw.add_argument("--image-size", type=int, default=DEFAULT_IMAGE_SIZE, help=f"image height = width in pixels (default {DEFAULT_IMAGE_SIZE})")
    mw.add_argument("--out", required=True, help="episode store folder (created, or resumed)")
    mw.add_argument("--seed", type=int, default=0, help="base collection seed (default 0)")
    mw.add_argument(
        "--max-attempts-per-demo", type=int, default=5,
        help="give up on a task after demos x this many expert runs (default 5)",
    )
    mw.add_argument("--render-quality", choices=("fast", "default"), default="fast",
                    help="fast: no shadows/reflections/multisampling (default); default: the model's settings")
    mw.add_argument("--steps-after-success", type=int, default=5,
                    help="steps kept after the first success (default 5)")
    mw.add_argument("--max-steps", type=int, default=500, help="episode limit in steps (default 500)")
    mw.add_argument("--action-target", choices=ACTION_TARGETS, default=DEFAULT_ACTION_TARGET,
                    help="the 8-d action: the expert's commanded setpoint and gripper effort (default; what "
                         "metaworld_cpu trains on) or the next frame's measured pose")
    mw.add_argument("--no-progress", action="store_true", help="no progress bars")
    mw.add_argument("--report", default=None, help="also write the per-task report as JSON to this file")
    mw.set_defaults(func=run_collect)

    cv = benchmarks.add_parser(
        "calvin",
        help="CALVIN scripted-expert demos in the real calvin_env",
        description=(
            "Run scripted experts in calvin_env from CALVIN's own initial conditions (never the "
            "evaluation's), keep the episodes CALVIN's task oracle reports done, and write them in "
            "the layout the CALVIN converter writes (static RGB-D and point cloud, proprio, actions, "
            "one of CALVIN's instructions). Resumable: re-run to continue. Needs calvin_env and "
            "calvin_models (docs/calvin.md)."
        ),
    )
    cv.add_argument("--tasks", required=True,
                    help="comma-separated CALVIN task ids or the paper's labels, or 'paper' for its six tasks")
    cv.add_argument("--demos", type=int, default=50, help="successful demos per task (default 50)")
    cv.add_argument("--out", required=True, help="episode store folder (created, or resumed)")
    cv.add_argument("--seed", type=int, default=0, help="collection seed: order of the start conditions and the "
                                                         "draws of their variants (default 0)")
    where = cv.add_mutually_exclusive_group(required=True)
    where.add_argument("--dataset-dir", help="a CALVIN split whose .hydra/merged_config.yaml builds the env")
    where.add_argument("--split-config", help="a folder for calvin_env's own configuration (scene D), written "
                                              "there if absent and used like --dataset-dir")
    cv.add_argument("--max-attempts-per-demo", type=int, default=3,
                    help="give up on a task after demos x this many candidate starts (default 3)")
    cv.add_argument("--max-steps", type=int, default=360, help="steps the expert gets (default 360, CALVIN's)")
    cv.add_argument("--steps-after-success", type=int, default=5, help="frames kept after the success (default 5)")
    cv.add_argument("--no-progress", action="store_true", help="no progress bars")
    cv.add_argument("--report", default=None, help="also write the per-task report as JSON to this file")
    cv.set_defaults(func=run_collect_calvin)


def run_collect(args: argparse.Namespace) -> int:
    """Run the collection described by the parsed arguments; 0 when every task is complete."""
    import torch

    from patchalign.envs.metaworld.collect import CollectConfig, collect, parse_cameras
    # Per-frame tensors are tiny: extra intra-op threads only contend.
    torch.set_num_threads(1)
    config = CollectConfig(
        tasks=tuple(args.tasks),
        demos=args.demos,
        cameras=parse_cameras(args.camera, args.cameras),
        image_size=args.image_size,
        seed=args.seed,
        max_attempts_per_demo=args.max_attempts_per_demo,
        render_quality=args.render_quality,
        steps_after_success=args.steps_after_success,
        max_steps=args.max_steps,
        action_target=args.action_target,
    )
    reports = collect(config, args.out, progress=not args.no_progress)
    for report in reports:
        print(report.summary())
    if args.report:
        write_text_atomic(args.report, json.dumps([r.to_dict() for r in reports], indent=2))
    incomplete = [r.task for r in reports if not r.complete]
    if incomplete:
        logger.error("incomplete tasks: %s", ", ".join(incomplete))
        return 1
    return 0


def run_collect_calvin(args: argparse.Namespace) -> int:
    """``patchalign collect calvin``; 0 when every task is complete."""
    import time

    import torch

    from patchalign.envs.calvin.collect import CalvinCollectConfig, collect_calvin
    from patchalign.envs.calvin.evaluate import CalvinEvalConfig, make_calvin_env, make_calvin_oracle, write_split_config
    from patchalign.envs.calvin.format import PAPER_TASKS
    from patchalign.envs.calvin.sim import CalvinSim
    from patchalign.envs.calvin.starts import collection_starts

    torch.set_num_threads(1)
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    if tasks == ["paper"]:
        tasks = list(PAPER_TASKS)
    config = CalvinCollectConfig(tasks=tuple(tasks), demos=args.demos, seed=args.seed,
                                 max_attempts_per_demo=args.max_attempts_per_demo, max_steps=args.max_steps,
                                 steps_after_success=args.steps_after_success)
    split = args.dataset_dir
    if args.split_config:
        split = args.split_config
        if not (Path(split) / ".hydra" / "merged_config.yaml").is_file():
            write_split_config(split)
    eval_config = CalvinEvalConfig(dataset_dir=split, static_camera=config.static_camera)
    sim = CalvinSim(make_calvin_env(eval_config), config.static_camera)
    started = time.perf_counter()
    try:
        reports = collect_calvin(config, args.out, sim=sim, oracle=make_calvin_oracle(eval_config),
                                 starts=lambda task: collection_starts(task, seed=config.seed),
                                 progress=not args.no_progress)
    finally:
        sim.close()
    for report in reports:
        print(report.summary())
    if args.report:
        write_text_atomic(args.report, json.dumps({
            "benchmark": "calvin", "store": str(args.out), "seed": config.seed, "demos": config.demos,
            "max_steps": config.max_steps, "steps_after_success": config.steps_after_success,
            "wall_seconds": round(time.perf_counter() - started, 1),
            "tasks": [r.to_dict() for r in reports]}, indent=2))
    incomplete = [r.task for r in reports if not r.complete]
    if incomplete:
        logger.error("incomplete tasks: %s", ", ".join(incomplete))
        return 1
    return 0


def _task_list(spec: str) -> list[str]:
    """argparse type of --tasks: a usage error (not a traceback) for unknown names."""
    from patchalign.envs.metaworld.tasks import parse_task_list

    try:
        return parse_task_list(spec)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from err


def _print_help(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    """``patchalign collect`` without a benchmark: say which exist."""
    parser.print_help()
    return 2
