"""``patchalign demo``: the whole pipeline on a CPU in bounded time (the README's first command).

1. collect Meta-World expert demos (RGB-D from the preset's camera at 128², commanded
   targets, resumable);
2. train the ``metaworld_cpu`` preset with ``fusion="patchalign"`` for its share of the
   budget, then — if the budget allows — the 3DDA ``baseline`` with the same share;
3. evaluate each on fresh episodes (evaluation seeds never overlap collection seeds);
4. print the success table, PatchAlign beside the baseline.

Everything lands in ``--out`` and every stage resumes: re-running the command skips finished
collection, continues unfinished training (from ``checkpoints/last``) and reuses finished
evaluations. The default budget is 30 minutes on 2 cores; the numbers it prints are what a
30-minute CPU run gives (low), not the paper's.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from pathlib import Path

log = logging.getLogger(__name__)

PRESET = "metaworld_cpu"
DEMO_TASKS = "reach-v3,button-press-topdown-v3,drawer-close-v3"
SECONDS_PER_EVAL_EPISODE = 30.0  # measured 35-70 s per 500-step episode on a loaded 2-core VM, less when idle


def _ensure_rendering() -> None:
    if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
        os.environ["MUJOCO_GL"] = "egl"


def _train_variant(store: Path, run_dir: Path, fusion: str, minutes: float, seed: int, overrides: list[str]) -> dict:
    from patchalign.train.config import apply_overrides, load_preset
    from patchalign.train.trainer import fit_once

    config = apply_overrides(load_preset(PRESET), [
        f"data.store={json.dumps(str(store))}", f"model.fusion={json.dumps(fusion)}",
        f"time_budget_minutes={minutes}", f"seed={seed}", *overrides,
    ])
    return fit_once(config, run_dir)


def run_demo(args: argparse.Namespace) -> int:
    _ensure_rendering()
    from patchalign.envs.metaworld.tasks import parse_task_list

    tasks = parse_task_list(args.tasks)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    budget = args.budget_minutes * 60

    store = out / "data"
    from patchalign.envs.metaworld.collect import CollectConfig, collect

    from patchalign.train.config import load_preset

    # The demonstrations are what the preset trains on: its cameras, image size and target.
    preset = load_preset(PRESET)
    action_target = "commanded" if preset.data.trajectory_target == "commanded" else "next_pose"
    reports = collect(CollectConfig(tasks=tuple(tasks), demos=args.demos, cameras=tuple(preset.data.cameras),
                                    image_size=preset.model.image_size, seed=args.seed,
                                    action_target=action_target), store)
    for report in reports:
        print(report.summary())

    variants = ["patchalign"] if args.skip_baseline else ["patchalign", "baseline"]
    eval_seconds = len(tasks) * args.episodes * SECONDS_PER_EVAL_EPISODE
    spent = time.monotonic() - started
    train_minutes = max(1.0, (budget - spent - len(variants) * eval_seconds) / len(variants) / 60)
    print(f"budget: {args.budget_minutes:.0f} min total; {train_minutes:.1f} min of training per variant, "
          f"{len(tasks)} tasks x {args.episodes} evaluation episodes")

    from patchalign.eval.cli import evaluate_metaworld
    from patchalign.eval.report import aggregate, write_report

    reports = {}
    for fusion in variants:
        left = budget - (time.monotonic() - started)
        if fusion != variants[0] and left < train_minutes * 60 + eval_seconds:
            print(f"skipping {fusion}: {left / 60:.1f} min left of the budget (needs "
                  f"{(train_minutes * 60 + eval_seconds) / 60:.1f}); rerun with a larger --budget-minutes")
            break
        run_dir = out / "runs" / fusion
        summary = _train_variant(store, run_dir, fusion, train_minutes, args.seed, args.set or [])
        if summary.get("stopped_by") == "signal":
            # An unfinished checkpoint must not be evaluated: its results would be reused as final.
            print(f"interrupted while training {fusion}; rerun the same command to resume")
            return 130
        report_dir = run_dir / "eval"
        if (report_dir / "results.json").is_file():
            reports[fusion] = json.loads((report_dir / "results.json").read_text())
            continue
        results = evaluate_metaworld(
            run_dir.resolve() / "checkpoints" / "last", tasks=tasks, episodes=args.episodes, seeds=[args.seed],
            replan_every=None, workers=args.workers, videos=args.videos,
            video_dir=report_dir / "videos" if args.videos else None, video_format="gif", device="cpu",
            precision="bf16", sampler=None, num_inference_steps=None,
        )
        write_report(results, report_dir, title=f"Meta-World demo: {fusion}")
        reports[fusion] = results

    print("\nsuccess rate (%), Meta-World, "
          f"{args.episodes} episodes per task, seed {args.seed}, random CLIP weights, CPU demo budget:")
    header = "| task | " + " | ".join(reports) + " |"
    print(header)
    print("|" + "---|" * (len(reports) + 1))
    aggregates = {name: aggregate(r) for name, r in reports.items()}
    by_task = {name: {score.task: score for score in agg.tasks} for name, agg in aggregates.items()}
    for task in tasks:
        cells = [f"{100 * by_task[n][task].mean:.0f}" for n in reports]
        print(f"| {task} | " + " | ".join(cells) + " |")
    print("| **mean** | " + " | ".join(f"{100 * a.mean:.1f}" for a in aggregates.values()) + " |")
    print(f"\ntotal time {(time.monotonic() - started) / 60:.1f} min; everything is in {out}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("demo", help="collect, train and evaluate on Meta-World within a CPU time budget",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", default=DEMO_TASKS, help=f"Meta-World tasks (default {DEMO_TASKS})")
    p.add_argument("--demos", type=int, default=10, help="expert demos per task")
    p.add_argument("--budget-minutes", type=float, default=30.0, help="total time budget")
    p.add_argument("--episodes", type=int, default=5, help="evaluation episodes per task")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1, help="parallel evaluation processes")
    p.add_argument("--videos", type=int, default=0, help="record this many evaluation episodes per task")
    p.add_argument("--skip-baseline", action="store_true", help="train and evaluate PatchAlign only")
    p.add_argument("--out", default="demo_out")
    p.add_argument("--set", action="append", metavar="FIELD=VALUE", help="override a metaworld_cpu field")
    p.set_defaults(func=run_demo)
