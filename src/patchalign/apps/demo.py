"""``patchalign demo``: the whole pipeline on a CPU in bounded time (the README's first command).

1. collect Meta-World expert demos (RGB-D from the preset's camera at 128², commanded
   targets, resumable);
2. train the ``metaworld_cpu`` preset with ``fusion="patchalign"`` for its share of the
   budget, then — if the budget allows — the 3DDA ``baseline`` with the same share;
3. evaluate each on fresh episodes (evaluation seeds never overlap collection seeds), with a
   300-step limit;
4. print the success table, PatchAlign beside the baseline.

The default tasks, push-wall and coffee-push, are the ones where the paper's claim should show:
the motion hinges on an object's exact position (the block beside the wall, the mug before the
machine), which the per-patch region features carry and the RGB-only baseline must infer. On
tasks whose motion hardly depends on where things are (the reach / button / drawer tasks of
earlier demos) both variants reach the same rates; the full tables are in RESULTS.md.

Everything lands in ``--out`` and every stage resumes: re-running the command skips finished
collection, continues unfinished training (from ``checkpoints/last``) and reuses finished
evaluations. The default budget is 30 minutes on 2 cores: before training, one evaluation
episode of an untrained policy is timed on this machine (the worst case: it runs the whole
step limit), the evaluations are planned from it, and the rest is training, both variants side
by side at one torch thread each; each trainer times its steps and plans the end of its
learning-rate schedule where its share runs out (at most 6000 steps), so a faster machine
trains longer, and both variants train the smaller of the two plans (the slower variant's), so
they are compared at equal steps. The numbers it prints are what a 30-minute CPU run gives, not
the paper's.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from pathlib import Path

from patchalign.errors import InvalidInputError

log = logging.getLogger(__name__)

PRESET = "metaworld_cpu"
DEMO_TASKS = "push-wall-v3,coffee-push-v3"
# Why these two, printed with the table (the module docstring says it at length).
WHY_THESE_TASKS = ("push-wall and coffee-push hinge on an object's exact position, which PatchAlign's "
                   "per-patch region features carry and the RGB-only baseline must infer; on tasks that do "
                   "not (reach, drawer-close) both reach the same rates. Full tables, several seeds and "
                   "budgets: RESULTS.md")
# The experts finish these tasks in 57-91 steps; RESULTS.md evaluates the medium tasks with this
# limit (every success of the closed-loop ceiling came within 240 steps).
EPISODE_STEPS = 300
# Steps of the evaluation probe (one lockstep batch of an untrained policy), scaled to EPISODE_STEPS.
PROBE_STEPS = 60
# Time outside the trainer's own budget clock: process start, imports, building the policy
# and the data loader, the final validation and checkpoint, the report.
STARTUP_SECONDS = 90.0
# Planned evaluation time is the probe's worst case times this (the machine's load varies).
EVAL_MARGIN = 1.1
# Training steps at most: each trainer plans its learning-rate schedule to end with its share of
# the budget (schedule_horizon "budget"), up to this many steps, where 6000 steps did better on
# these tasks than the preset's 2000 (docs/experiments/metaworld-demo3-10demos-6000steps.md).
MAX_STEPS = 6000
# Where the variants' trainers publish their budget plans (TrainConfig.schedule_peers), under runs/.
SCHEDULE_PLANS = "schedule_plans"


def _ensure_rendering() -> None:
    if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
        os.environ["MUJOCO_GL"] = "egl"


def _evaluate(checkpoint: Path | None, tasks: list[str], episodes: int, seed: int, workers: int, videos: int,
              video_dir: Path | None, max_steps: int = EPISODE_STEPS) -> dict:
    from patchalign.envs.metaworld.evaluate import evaluate_metaworld

    return evaluate_metaworld(
        checkpoint, tasks=tasks, episodes=episodes, seeds=[seed], replan_every=None, workers=workers,
        videos=videos, video_dir=video_dir, video_format="gif", device="cpu", precision="auto", sampler=None,
        num_inference_steps=None, max_steps=max_steps, progress=False,
    )


def planned_eval_seconds(probe_s: float, probe_steps: int, tasks: int, episodes: int) -> float:
    """Worst-case evaluation time of one variant from a probe of one lockstep batch.

    ``probe_s`` is the wall time of :data:`METAWORLD_BATCH_EPISODES` (or ``episodes``, if fewer)
    untrained episodes run in lockstep for ``probe_steps`` steps; every batch of every task is
    planned to run the whole :data:`EPISODE_STEPS` (an untrained policy never succeeds: the worst
    case of a trained one).
    """
    from patchalign.envs.metaworld.evaluate import METAWORLD_BATCH_EPISODES

    batches = -(-episodes // METAWORLD_BATCH_EPISODES)
    return EVAL_MARGIN * probe_s * (EPISODE_STEPS / probe_steps) * batches * tasks


def probe_eval_seconds(out: Path, task: str, seed: int, overrides: list[str], episodes: int) -> float:
    """Wall time of one lockstep batch of evaluation episodes of an untrained PatchAlign policy on
    ``task``, :data:`PROBE_STEPS` steps long, measured on this machine under its current load.
    """
    import torch

    from patchalign.envs.metaworld.evaluate import METAWORLD_BATCH_EPISODES

    from patchalign.policy.modeling import PatchAlignPolicy
    from patchalign.train.checkpoint import is_policy_folder
    from patchalign.train.config import apply_overrides, load_preset

    torch.set_num_threads(1)
    model = apply_overrides(load_preset(PRESET), ["model.fusion=\"patchalign\"", *overrides]).model
    folder = out / "probe_policy"
    if not is_policy_folder(folder):
        PatchAlignPolicy(model).save_pretrained(folder)
    tic = time.monotonic()
    # A seed the evaluations never use.
    _evaluate(folder, [task], min(episodes, METAWORLD_BATCH_EPISODES), seed + 10_000, 1, 0, None,
              max_steps=PROBE_STEPS)
    return time.monotonic() - tic


def plan_training_minutes(budget_s: float, spent_s: float, eval_s: float, variants: int, parallel: bool) -> float:
    """Training minutes per variant that fit the rest of the budget.

    Args:
        budget_s: the whole budget; spent_s: used so far (collection, the probe).
        eval_s: planned evaluation time of one variant.
        variants: how many variants train; parallel: whether they run side by side.
    """
    rounds = 1 if parallel else variants
    left = budget_s - spent_s - rounds * (eval_s + STARTUP_SECONDS)
    return max(0.5, left / rounds / 60)


def _variant_job(job: dict) -> dict:
    """Train, then evaluate, one variant (in its own process when the variants run in parallel)."""
    _ensure_rendering()
    import torch

    from patchalign.envs.report import write_report
    from patchalign.train.variant import train_variant

    torch.set_num_threads(1)
    run_dir = Path(job["run_dir"])
    summary = train_variant(PRESET, Path(job["store"]), run_dir, job["fusion"], job["seed"], minutes=job["minutes"],
                            overrides=["num_threads=1", *job["overrides"]], progress=job["progress"])
    if summary.get("stopped_by") == "signal":
        # An unfinished checkpoint must not be evaluated: its results would be reused as final.
        return {"fusion": job["fusion"], "interrupted": True}
    report_dir = run_dir / "eval"
    if (report_dir / "results.json").is_file():
        return {"fusion": job["fusion"], "results": json.loads((report_dir / "results.json").read_text())}
    tic = time.monotonic()
    results = _evaluate(run_dir.resolve() / "checkpoints" / "last", job["tasks"], job["episodes"], job["seed"],
                        1, job["videos"], report_dir / "videos" if job["videos"] else None)
    results["meta"]["demo_eval_seconds"] = round(time.monotonic() - tic, 1)
    results["meta"]["train_steps"] = summary.get("step")
    write_report(results, report_dir, title=f"Meta-World demo: {job['fusion']}")
    return {"fusion": job["fusion"], "results": results}


def _build_feature_cache(preset, store: Path, overrides: list[str]) -> None:
    """Build the preset's frozen-feature cache of the store now, inside the measured time.

    Both variants read the same cache; built here (both cores), its time is in the plan's
    "spent so far" instead of inside a trainer's budget clock.
    """
    from patchalign.data import EpisodeStore
    from patchalign.train.config import apply_overrides
    from patchalign.train.feature_cache import FeatureCache, sampler_config_for

    config = apply_overrides(preset, [f"data.store={json.dumps(str(store))}", *overrides])
    if config.feature_cache == "off":
        return
    folder = None if config.feature_cache == "auto" else config.feature_cache
    tic = time.monotonic()
    FeatureCache.for_training(EpisodeStore.open(store), sampler_config_for(config), config.model, folder=folder,
                              dtype=config.feature_cache_dtype, progress=False)
    print(f"frozen-feature cache ready ({time.monotonic() - tic:.0f} s)")


def run_demo(args: argparse.Namespace) -> int:
    _ensure_rendering()
    from patchalign.envs.metaworld.tasks import parse_task_list

    tasks = list(parse_task_list(args.tasks))
    for name in ("budget_minutes", "demos", "episodes"):
        if not getattr(args, name) > 0:
            raise InvalidInputError(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
    for name in ("seed", "videos"):
        if getattr(args, name) < 0:
            raise InvalidInputError(f"--{name} must be >= 0, got {getattr(args, name)}")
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

    _build_feature_cache(preset, store, args.set or [])

    variants = ["patchalign"] if args.skip_baseline else ["patchalign", "baseline"]
    # One torch thread per process: on a 2-core machine with other work, two threads per process
    # collapse (docs/experiments/speed-train-step-presets.md); two variants then train side by
    # side, one core each.
    parallel = len(variants) > 1 and (os.cpu_count() or 1) >= 2 and not args.sequential
    probe_s = probe_eval_seconds(out, tasks[0], args.seed, args.set or [], args.episodes)
    eval_s = planned_eval_seconds(probe_s, PROBE_STEPS, len(tasks), args.episodes)
    train_minutes = plan_training_minutes(budget, time.monotonic() - started, eval_s, len(variants), parallel)
    print(f"budget: {args.budget_minutes:.0f} min total; {len(tasks)} tasks x {args.episodes} episodes "
          f"({EPISODE_STEPS}-step limit, episodes in lockstep) plan up to {eval_s / 60:.1f} min per "
          f"variant; {train_minutes:.1f} min of training per variant, "
          f"{'the variants side by side, one thread each' if parallel else 'one variant after the other'}")
    overrides = ['schedule_horizon="budget"', f"max_steps={MAX_STEPS}"]
    if len(variants) > 1:  # compared at equal steps: both end at the slower variant's plan
        overrides.append(f"schedule_peers={json.dumps(str(out / 'runs' / SCHEDULE_PLANS))}")
    overrides += args.set or []
    jobs = [{"fusion": f, "store": str(store), "run_dir": str(out / "runs" / f), "minutes": train_minutes,
             "seed": args.seed, "overrides": overrides, "tasks": tasks, "episodes": args.episodes,
             "videos": args.videos, "progress": i == 0} for i, f in enumerate(variants)]
    if parallel:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(len(jobs), mp_context=multiprocessing.get_context("spawn")) as pool:
            outcomes = list(pool.map(_variant_job, jobs))
    else:
        outcomes = [_variant_job(job) for job in jobs]
    if any(o.get("interrupted") for o in outcomes):
        print("interrupted while training; rerun the same command to resume")
        return 130

    from patchalign.envs.report import aggregate

    results = {o["fusion"]: o["results"] for o in outcomes}
    print(f"\nsuccess rate (%), Meta-World, {args.episodes} episodes per task ({EPISODE_STEPS}-step limit), "
          f"seed {args.seed}, random CLIP weights, CPU demo budget:")
    print("| task | " + " | ".join(results) + " |")
    print("|" + "---|" * (len(results) + 1))
    aggregates = {name: aggregate(r) for name, r in results.items()}
    by_task = {name: {score.task: score for score in agg.tasks} for name, agg in aggregates.items()}
    for task in tasks:
        print(f"| {task} | " + " | ".join(f"{100 * by_task[n][task].mean:.0f}" for n in results) + " |")
    print("| **mean** | " + " | ".join(f"{100 * a.mean:.1f}" for a in aggregates.values()) + " |")
    if args.tasks == DEMO_TASKS:
        print(f"why these tasks: {WHY_THESE_TASKS}")
    steps = ", ".join(f"{n} {r['meta'].get('train_steps')}" for n, r in results.items())
    shared = (" (each variant planned the steps that fit its share of the budget; both train the smaller "
              "plan, the slower variant's)") if len(results) > 1 else ""
    print(f"training steps: {steps}{shared}")
    print(f"\ntotal time {(time.monotonic() - started) / 60:.1f} min of a {args.budget_minutes:.0f}-minute budget; "
          f"everything is in {out}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("demo", help="collect, train and evaluate on Meta-World within a CPU time budget",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", default=DEMO_TASKS, help=f"Meta-World tasks (default {DEMO_TASKS})")
    p.add_argument("--demos", type=int, default=10, help="expert demos per task")
    p.add_argument("--budget-minutes", type=float, default=30.0, help="total time budget")
    p.add_argument("--episodes", type=int, default=20, help="evaluation episodes per task (3D Diffusion Policy's "
                   "protocol: 20)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1, help="parallel evaluation processes")
    p.add_argument("--videos", type=int, default=0, help="record this many evaluation episodes per task")
    p.add_argument("--skip-baseline", action="store_true", help="train and evaluate PatchAlign only")
    p.add_argument("--sequential", action="store_true",
                   help="train the variants one after the other (default: side by side, one thread each, "
                        "when the machine has 2 or more cores)")
    p.add_argument("--out", default="demo_out")
    p.add_argument("--set", action="append", metavar="FIELD=VALUE", help="override a metaworld_cpu field")
    p.set_defaults(func=run_demo)
