"""``patchalign curve``: closed-loop success against training step, beside the validation error.

    patchalign curve --runs runs/patchalign_s0,runs/baseline_s0 --tasks reach-v3,drawer-close-v3 \\
        --episodes 10 --seeds 0 --steps 500,1000,2000 --max-steps 200 --out runs/curve \\
        [--ceiling runs/ceiling/results.json] [--levels 30,40,50]
    patchalign curve --benchmark calvin --dataset-dir splits/D --runs runs/pa_s0,runs/base_s0 \\
        --steps 1000,2000,3000 --out eval/calvin_six    # the paper's six tasks x 25 trials

Every listed step checkpoint (``RUN/checkpoints/<step>``) of every run is evaluated on
Meta-World (``--tasks``, 10 episodes per task and seed, 200 steps unless given) or on CALVIN
(the tasks protocol of ``patchalign eval --benchmark calvin``: the paper's six tasks and 25
trials from CALVIN's sequences unless given) with the same episodes; each evaluation is a normal report
(``OUT/<run>/<step>/results.json``) and is reused when the command is run again, so an
interrupted curve resumes. ``OUT/curve.json`` holds, per run, the mean success over tasks and
seeds at each step and the run's validation curve with the trivial predictors' errors on the
same samples; ``OUT/curve.png`` draws both, with the closed-loop ceiling (``--ceiling``, a
``patchalign eval --oracle`` report) as a reference line.

Every point also carries the training time its checkpoint had cost (``train_seconds``: the
trainer's clock, validations included) and the held-out position error logged at its step;
``--levels`` reports, per run, the first checkpoint whose mean success reaches each level (in
%), its step and its training minutes: the time to success that
``benchmarks/time_to_success.py`` measures for a whole recipe.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Any

from patchalign.apps.arguments import natural_list, percent_list
from patchalign.atomic import write_json_atomic
from patchalign.envs.metaworld.evaluate import METAWORLD_BATCH_EPISODES
from patchalign.errors import InvalidInputError, read_json_input
from patchalign.precision import PRECISION_CHOICES

log = logging.getLogger(__name__)

# Meta-World's curve defaults: shorter than an evaluation's (20 episodes, 500 steps), since a
# curve evaluates many checkpoints. CALVIN's come from its protocol (CalvinEvalConfig).
METAWORLD_CURVE_EPISODES = 10
METAWORLD_CURVE_MAX_STEPS = 200


def step_checkpoints(run_dir: Path, steps: list[int] | None) -> dict[int, Path]:
    """``{step: folder}`` of a run's complete step checkpoints (all, or the listed ``steps``)."""
    from patchalign.train.checkpoint import step_dirs

    found = {int(p.name): p for p in step_dirs(run_dir)}
    if steps is None:
        return found
    missing = [s for s in steps if s not in found]
    if missing:
        raise InvalidInputError(f"{run_dir} has no complete checkpoint at step(s) {missing}; it has {sorted(found)}")
    return {s: found[s] for s in steps}


def run_label(run_dir: Path) -> str:
    from patchalign.train.checkpoint import run_train_config

    config = run_train_config(run_dir)
    return f"{config['model']['fusion']} (seed {config.get('seed', 0)})"


def mean_success(results: dict[str, Any]) -> float:
    """Mean success over tasks and evaluation seeds of a Meta-World report."""
    rates = [r for task in results["tasks"].values() for r in task["successes"]]
    return sum(rates) / len(rates)


def checkpoint_train_seconds(checkpoint: Path) -> float | None:
    """The training time (s) a step checkpoint had cost, from its trainer state; ``None`` for
    checkpoints written before the trainer kept the clock."""
    from patchalign.train.checkpoint import load_training_state

    seconds = load_training_state(checkpoint).get("train_seconds")
    return None if seconds is None else float(seconds)


def value_at_step(curve: tuple[list[int], list[float]] | None, step: int) -> float | None:
    """The value a ``(steps, values)`` curve logged at exactly ``step``, or ``None``."""
    if curve is None:
        return None
    steps, values = curve
    return next((v for s, v in zip(steps, values) if s == step), None)


def first_reaching(points: list[dict[str, Any]], levels: list[float]) -> dict[str, dict[str, Any] | None]:
    """``{"50": {"step", "train_minutes", "success", "position_error_cm"} | None}``: per level (a
    success rate in %), the first point (in step order) whose mean success is at least the level;
    ``None`` where no point reaches it.

    Points are ``{"step", "success" (a fraction), "train_seconds", "position_error_cm"}``, the
    last two possibly ``None``. "First" is by step, not by the best point, and a level reached
    and lost again still counts as reached at its first step: the time a user would have had a
    policy that good, had they evaluated that checkpoint.
    """
    ordered = sorted(points, key=lambda p: p["step"])
    out: dict[str, dict[str, Any] | None] = {}
    for level in levels:
        if not 0 < level <= 100:
            raise InvalidInputError(f"success levels are percentages in (0, 100], got {level}")
        hit = next((p for p in ordered if 100 * p["success"] >= level - 1e-9), None)
        out[f"{level:g}"] = None if hit is None else {
            "step": hit["step"], "success": hit["success"], "position_error_cm": hit.get("position_error_cm"),
            "train_minutes": None if hit.get("train_seconds") is None else hit["train_seconds"] / 60,
        }
    return out


def format_levels(label: str, reached: dict[str, dict[str, Any] | None]) -> str:
    """One line: ``label: 30 % at step 1500 (12.3 min), 40 % at ..., 50 % not reached``."""
    parts = []
    for level, hit in reached.items():
        if hit is None:
            parts.append(f"{level} % not reached")
        else:
            minutes = "training time unknown" if hit["train_minutes"] is None else f"{hit['train_minutes']:.1f} min"
            parts.append(f"{level} % at step {hit['step']} ({minutes})")
    return f"{label}: " + ", ".join(parts)


def evaluate_checkpoint(checkpoint: Path, args: argparse.Namespace, tasks: list[str], seeds: list[int]) -> dict[str, Any]:
    """One checkpoint's report on ``args.benchmark`` with the curve's episodes (``args.episodes``
    and ``args.max_steps``: ``None`` takes the benchmark's default)."""
    if args.benchmark == "calvin":
        from patchalign.apps.evaluate import calvin_eval_config
        from patchalign.envs.calvin.evaluate import evaluate_calvin
        from patchalign.envs.predictors import CheckpointPredictor
        from patchalign.train.checkpoint import train_config_of

        config = calvin_eval_config(train_config_of(checkpoint), dataset_dir=args.dataset_dir, tasks=tasks,
                                    episodes=args.episodes, max_steps=args.max_steps,
                                    instructions_file=args.instructions)
        predictor = CheckpointPredictor(str(checkpoint), device="cpu", precision=args.precision)
        return evaluate_calvin(predictor, config, seeds=seeds, checkpoint=str(checkpoint))
    from patchalign.envs.metaworld.evaluate import evaluate_metaworld

    return evaluate_metaworld(
        checkpoint, tasks=tasks, episodes=args.episodes, seeds=seeds, replan_every=None,
        workers=args.workers, videos=0, video_dir=None, video_format="gif", device="cpu",
        precision=args.precision, sampler=None, num_inference_steps=None, progress=False,
        max_steps=args.max_steps, batch_episodes=args.batch_episodes,
    )


def run_curve(args: argparse.Namespace) -> int:
    from patchalign.train.run_metrics import validation_curves
    from patchalign.envs.report import write_report

    runs = [Path(r) for r in args.runs.split(",") if r]
    tasks = [t for t in (args.tasks or "").split(",") if t]
    if args.benchmark == "metaworld" and not tasks:
        raise InvalidInputError("--tasks is required for Meta-World (e.g. --tasks reach-v3,push-v3)")
    if args.benchmark == "calvin":
        from patchalign.envs.calvin.evaluate import validate_dataset_dir

        validate_dataset_dir(args.dataset_dir)  # before any checkpoint is read
    seeds = list(args.seeds)
    steps = args.steps
    levels = list(args.levels or [])
    out = Path(args.out)
    if args.benchmark == "metaworld":
        args.episodes = args.episodes or METAWORLD_CURVE_EPISODES
        args.max_steps = args.max_steps or METAWORLD_CURVE_MAX_STEPS
    curve: dict[str, Any] = {"benchmark": args.benchmark, "tasks": tasks, "seeds": seeds, "episodes": args.episodes,
                             "max_steps": args.max_steps, "runs": {}}
    if args.ceiling:
        ceiling = read_json_input(args.ceiling, "the --ceiling report")
        if not isinstance(ceiling, dict) or not isinstance(ceiling.get("tasks"), dict):
            raise InvalidInputError(f"the --ceiling report {args.ceiling} is not a 'patchalign eval' results.json")
        absent = [t for t in tasks if t not in ceiling["tasks"]]
        if absent:
            raise InvalidInputError(f"the ceiling report {args.ceiling} has no {absent}")
        curve["ceiling"] = mean_success({"tasks": {t: ceiling["tasks"][t] for t in tasks or ceiling["tasks"]}})
    for run_dir in runs:
        label = run_label(run_dir)
        validation_curves_of_run = validation_curves(run_dir)
        points = []
        for step, checkpoint in step_checkpoints(run_dir, steps).items():
            report_dir = out / run_dir.name / f"{step:08d}"
            if (report_dir / "results.json").is_file():
                results = json.loads((report_dir / "results.json").read_text())
            else:
                results = evaluate_checkpoint(checkpoint, args, tasks, seeds)
                write_report(results, report_dir, title=f"{label}, step {step}")
            points.append({"step": step, "success": mean_success(results),
                           "per_task": {t: sum(v["successes"]) / len(v["successes"]) for t, v in results["tasks"].items()},
                           "train_seconds": checkpoint_train_seconds(checkpoint),
                           "position_error_cm": value_at_step(validation_curves_of_run.get("model"), step)})
            log.info("%s step %d: success %.2f", label, step, points[-1]["success"])
        validation = {name: {"steps": s, "values": v} for name, (s, v) in validation_curves_of_run.items()}
        if not curve["tasks"] and points:
            curve["tasks"] = list(results["tasks"])  # CALVIN's default: the protocol's tasks
        if curve["episodes"] is None and points:  # CALVIN's defaults, as its reports record them
            curve["episodes"] = next(iter(results["tasks"].values()))["episodes"]
            curve["max_steps"] = results.get("meta", {}).get("max_steps")
        curve["runs"][str(run_dir)] = {"label": label, "success": points, "validation_position_error_cm": validation}
        if levels:
            curve["runs"][str(run_dir)]["first_reaching"] = first_reaching(points, levels)
    write_json_atomic(out / "curve.json", curve)
    plot_curve(curve, out / "curve.png")
    for run in curve["runs"].values():
        print(run["label"], " ".join(f"{p['step']}:{100 * p['success']:.0f}%" for p in run["success"]))
        if "first_reaching" in run:
            print("  " + format_levels("first reaching", run["first_reaching"]))
    print(f"wrote {out / 'curve.json'}, {out / 'curve.png'}")
    return 0


def plot_curve(curve: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from patchalign.train.run_metrics import TRIVIAL_LINES

    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
    references: dict[str, set[float]] = {}
    for run in curve["runs"].values():
        points = run["success"]
        left.plot([p["step"] for p in points], [100 * p["success"] for p in points], marker="o", label=run["label"])
        validation = run["validation_position_error_cm"]
        if "model" in validation:
            right.plot(validation["model"]["steps"], validation["model"]["values"], marker=".", label=run["label"])
        for name, series in validation.items():
            if name != "model" and series["values"]:
                references.setdefault(name, set()).add(round(series["values"][-1], 6))
    if "ceiling" in curve:
        left.axhline(100 * curve["ceiling"], color="gray", linestyle="--", label="closed-loop ceiling (oracle)")
    for name, label, style in TRIVIAL_LINES:
        for i, value in enumerate(sorted(references.get(name, ()))):
            right.axhline(value, color="gray", linestyle=style, linewidth=1, label=label if i == 0 else None)
    left.set(xlabel="training step", ylabel="success rate (%)", ylim=(0, 105),
             title=f"closed-loop success, {len(curve['tasks'])} tasks x {curve['episodes']} episodes x "
                   f"{len(curve['seeds'])} seeds")
    right.set(xlabel="training step", ylabel="validation position error (cm)", title="held-out error")
    left.legend(fontsize=7)
    right.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def register(subparsers) -> None:
    p = subparsers.add_parser("curve", help="Meta-World or CALVIN success of a run's checkpoints against training step",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", required=True, help="comma-separated run folders")
    p.add_argument("--benchmark", choices=("metaworld", "calvin"), default="metaworld")
    p.add_argument("--tasks", help="comma-separated tasks (required for Meta-World; CALVIN: default the paper's six)")
    p.add_argument("--episodes", type=int,
                   help=f"episodes per task and seed (default: Meta-World {METAWORLD_CURVE_EPISODES}, CALVIN its protocol's 25)")
    p.add_argument("--seeds", type=natural_list, default=[0], help="comma-separated evaluation seeds")
    p.add_argument("--steps", type=natural_list,
                   help="comma-separated checkpoint steps (default: every step checkpoint)")
    p.add_argument("--max-steps", type=int,
                   help=f"episode step limit (default: Meta-World {METAWORLD_CURVE_MAX_STEPS}, CALVIN 360 per subtask)")
    p.add_argument("--dataset-dir", help="CALVIN: the data set split folder whose .hydra/merged_config.yaml builds the env")
    p.add_argument("--instructions", help="CALVIN: JSON {task: instruction} or CALVIN's validation YAML (default: as "
                   "patchalign eval: calvin_models' validation annotations, then the training store's)")
    p.add_argument("--precision", choices=PRECISION_CHOICES, default="auto",
                   help="evaluation precision (default auto: bf16 where the device multiplies it natively, else fp32)")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--batch-episodes", type=int, default=METAWORLD_BATCH_EPISODES,
                   help="episodes run in lockstep, their plans predicted in one batch (1 = one at a time)")
    p.add_argument("--ceiling", help="a 'patchalign eval --oracle' results.json to draw as the ceiling")
    p.add_argument("--levels", type=percent_list, help="comma-separated success levels in %% (e.g. 30,40,50): report the first "
                   "checkpoint reaching each, with its step and training minutes")
    p.add_argument("--out", required=True)
    p.set_defaults(func=run_curve)
