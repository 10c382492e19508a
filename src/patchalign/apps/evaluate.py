"""``patchalign eval``: evaluate a checkpoint on Meta-World, RLBench or CALVIN.

    patchalign eval --checkpoint CKPT --benchmark metaworld --tasks reach-v3,push-v3 \\
                    --episodes 20 --seeds 0,1,2 --out DIR [--workers 2] [--videos 2]
    patchalign eval --oracle --preset metaworld_cpu --benchmark metaworld --tasks medium \\
                    --episodes 20 --seeds 0 --out DIR         # the closed-loop ceiling
    patchalign eval --checkpoint CKPT --tasks medium --videos 3 --videos-of failures --out DIR
    patchalign eval --checkpoint CKPT --benchmark calvin --dataset-dir SPLIT     # 6 tasks x 25
    patchalign eval --checkpoint CKPT --benchmark calvin --dataset-dir SPLIT \
                    --calvin-protocol chains --episodes 1000                   # CALVIN's chains
    patchalign eval --oracle --preset calvin_cpu --benchmark calvin --dataset-dir SPLIT   # its ceiling

Writes ``results.json``, ``results.md`` and ``results.png`` into ``--out`` (the same report
for every benchmark). On Meta-World every episode also records what it did (the phase it ended
in, distances; ``patchalign failures`` tabulates them). The checkpoint may be a run folder (its ``checkpoints/last``, or
``checkpoints/best`` with ``--best``) or a checkpoint folder.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any

from patchalign.apps.arguments import natural_list
from patchalign.envs.metaworld.evaluate import METAWORLD_BATCH_EPISODES, METAWORLD_EPISODES, evaluate_metaworld
from patchalign.errors import InputNotFoundError, InvalidInputError
from patchalign.envs.predictors import CheckpointPredictor
from patchalign.precision import PRECISION_CHOICES
from patchalign.train.checkpoint import policy_folder, train_config_of

log = logging.getLogger(__name__)


def _oracle_train_config(args: argparse.Namespace, default_preset: str = "metaworld_cpu") -> dict[str, Any]:
    from patchalign.train.config import TrainConfig, apply_overrides, load_preset

    if args.preset and args.config:
        raise InvalidInputError("--oracle takes --preset or --config, not both")
    if args.config:
        config = TrainConfig.load(args.config)
    else:
        config = load_preset(args.preset or default_preset)
    if args.set:
        config = apply_overrides(config, args.set)
    return config.to_dict()


def calvin_instructions(train_config: dict[str, Any], instructions_file: str | None = None) -> dict[str, str]:
    """CALVIN's validation annotations, overridden by the training store's, overridden by
    ``instructions_file`` (--instructions)."""
    from patchalign.envs.calvin.evaluate import calvin_validation_instructions, first_instructions, load_instructions

    instructions = dict(calvin_validation_instructions() or {})
    store = train_config.get("data", {}).get("store")
    if store and Path(store).exists():
        from patchalign.data import EpisodeStore
        from patchalign.envs.calvin.format import instructions_of_store_tasks

        instructions.update(first_instructions(instructions_of_store_tasks(EpisodeStore.open(store))))
    if instructions_file:
        instructions.update(load_instructions(instructions_file))
    return instructions


def calvin_eval_config(train_config: dict[str, Any], *, dataset_dir: str | None, tasks: list[str] | None = None,
                       episodes: int | None = None, max_steps: int | None = None, execute_steps: int | None = None,
                       instructions_file: str | None = None, chains: bool = False):
    """The :class:`CalvinEvalConfig` of a policy trained with ``train_config``: the protocol's
    defaults unless ``tasks``/``episodes``/``max_steps``/``execute_steps`` are given (the
    last: poses of each plan executed before the next, default all), the policy's history length
    and image size, and an instruction for every task (checked for the tasks protocol).
    ``dataset_dir`` is checked first, before minutes of CALVIN's sequence search."""
    from patchalign.envs.calvin.evaluate import CalvinEvalConfig, validate_dataset_dir

    validate_dataset_dir(dataset_dir)
    model = train_config["model"]
    trials = {"trials_per_task": episodes} if episodes and not chains else {}
    if max_steps:
        trials["max_steps"] = max_steps
    if execute_steps:
        trials["execute_steps"] = execute_steps
    config = CalvinEvalConfig(**({"tasks": tuple(tasks)} if tasks else {}), **trials,
                              nhist=int(model["num_history"]), image_size=(int(model["image_size"]),) * 2,
                              instructions=calvin_instructions(train_config, instructions_file), dataset_dir=dataset_dir)
    if not chains:
        config.require_instructions(config.task_ids)
    return config


def _evaluate_calvin_cli(args: argparse.Namespace, folder: Path | None, tasks: list[str], seeds: list[int]) -> dict[str, Any]:
    from patchalign.envs.calvin.evaluate import (
        evaluate_calvin,
        evaluate_calvin_chains,
        initial_states_from_store,
        validate_dataset_dir,
    )

    validate_dataset_dir(args.dataset_dir)  # before the checkpoint or preset is read
    cfg = train_config_of(folder) if folder is not None else _oracle_train_config(args, default_preset="calvin")
    chains = args.calvin_protocol == "chains"
    config = calvin_eval_config(cfg, dataset_dir=args.dataset_dir, tasks=tasks, episodes=args.episodes,
                                max_steps=args.max_steps, execute_steps=args.replan_every,
                                instructions_file=args.instructions, chains=chains)
    if folder is None:
        from patchalign.envs.calvin.oracle import CalvinExpertOracle
        from patchalign.train.config import TrainConfig
        from patchalign.train.feature_cache import sampler_config_for

        sampler = sampler_config_for(TrainConfig.from_dict(cfg))
        predictor = CalvinExpertOracle(sampler, max_steps=config.max_steps)
        checkpoint = "oracle"
    else:
        predictor = CheckpointPredictor(str(folder), device=args.device, precision=args.precision,
                                        sampler=args.sampler, num_inference_steps=args.num_inference_steps,
                                        compile_policy=args.compile)
        checkpoint = str(folder)
    if chains:
        results = evaluate_calvin_chains(predictor, config, num_sequences=args.episodes or 1000, seeds=seeds,
                                         checkpoint=checkpoint)
    else:
        initial_states = None
        if args.initial_states == "store":
            from patchalign.data import EpisodeStore

            store = cfg.get("data", {}).get("store")
            if not store or not Path(store).exists():
                raise InputNotFoundError(f"--initial-states store: the checkpoint's training store {store!r} is not here")
            initial_states = initial_states_from_store(EpisodeStore.open(store), list(config.task_ids),
                                                       config.trials_per_task)
        results = evaluate_calvin(predictor, config, initial_states=initial_states, seeds=seeds, checkpoint=checkpoint)
    if folder is None:
        results["meta"].update(predictor="oracle", horizon=predictor.sampler.horizon,
                               trajectory_to_keyframe=predictor.sampler.trajectory_to_keyframe,
                               trajectory_target=predictor.sampler.trajectory_target,
                               preset=args.config or args.preset or "calvin", branch_steps=predictor.branch_steps)
    return results


def run_eval(args: argparse.Namespace) -> int:
    from patchalign.envs.report import write_report

    seeds = list(args.seeds)
    tasks = [t for t in (args.tasks or "").split(",") if t]
    if args.oracle:
        if args.checkpoint:
            raise InvalidInputError("--oracle evaluates the expert's training target: give no --checkpoint")
        if args.benchmark not in ("metaworld", "calvin"):
            raise InvalidInputError("--oracle is available for --benchmark metaworld and calvin (it needs the scripted experts)")
        folder = None
        out = Path(args.out or f"eval_{args.benchmark}_oracle")
    else:
        if not args.checkpoint:
            raise InvalidInputError("--checkpoint is required (or --oracle for the closed-loop ceiling)")
        folder = policy_folder(args.checkpoint, best=args.best)
        out = Path(args.out or (folder / f"eval_{args.benchmark}"))
    if args.benchmark == "metaworld":
        from patchalign.envs.metaworld.tasks import parse_task_list

        if not tasks:
            raise InvalidInputError("--tasks is required for Meta-World (e.g. --tasks reach-v3,push-v3)")
        tasks = list(parse_task_list(args.tasks))
        results = evaluate_metaworld(
            folder, oracle_config=_oracle_train_config(args) if args.oracle else None, tasks=tasks,
            episodes=args.episodes or METAWORLD_EPISODES, seeds=seeds, replan_every=args.replan_every,
            workers=args.workers, videos=args.videos, video_dir=out / "videos" if args.videos else None,
            video_format=args.video_format, device=args.device, precision=args.precision,
            sampler=args.sampler, num_inference_steps=args.num_inference_steps, max_steps=args.max_steps,
            compile_policy=args.compile, batch_episodes=args.batch_episodes, videos_of=args.videos_of,
        )
    elif args.benchmark == "rlbench":
        from patchalign.envs.rlbench.evaluate import RLBenchEvalConfig, evaluate_rlbench

        model = train_config_of(folder)["model"]
        # Each benchmark's config owns its protocol's episode count (25 for RLBench and CALVIN).
        episodes = {"episodes_per_task": args.episodes} if args.episodes else {}
        config = RLBenchEvalConfig(**({"tasks": tuple(tasks)} if tasks else {}), **episodes,
                                   nhist=int(model["num_history"]),
                                   image_size=(int(model["image_size"]),) * 2)
        predictor = CheckpointPredictor(str(folder), device=args.device, precision=args.precision,
                                        sampler=args.sampler, num_inference_steps=args.num_inference_steps,
                                        compile_policy=args.compile)
        results = evaluate_rlbench(predictor, config, seeds=seeds, checkpoint=str(folder))
    else:
        results = _evaluate_calvin_cli(args, folder, tasks, seeds)
    paths = write_report(results, out, title=f"{args.benchmark}: {folder.name if folder else 'oracle (closed-loop ceiling)'}")
    print((out / "results.md").read_text())
    print(f"wrote {', '.join(str(p) for p in paths.values())}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("eval", help="evaluate a checkpoint on a benchmark",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", help="run folder or checkpoint folder")
    p.add_argument("--oracle", action="store_true",
                   help="Meta-World, CALVIN: evaluate the closed-loop ceiling instead of a checkpoint: a perfect "
                        "learner of the training target of --preset/--config (the scripted expert rolled forward in "
                        "a branch of the simulation at every plan), on the same trials, through the same execution")
    p.add_argument("--preset", help="--oracle: the preset whose training target is evaluated (default metaworld_cpu; "
                                    "CALVIN: calvin)")
    p.add_argument("--config", help="--oracle: a train config JSON instead of a preset")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="--oracle: override a field of the preset (repeatable)")
    p.add_argument("--best", action="store_true", help="use the run's checkpoints/best")
    p.add_argument("--benchmark", choices=("metaworld", "rlbench", "calvin"), default="metaworld")
    p.add_argument("--tasks", help="comma-separated task names (RLBench/CALVIN: default the paper's)")
    p.add_argument("--episodes", type=int,
                   help=f"episodes per task and seed (default: the protocol's, Meta-World {METAWORLD_EPISODES}, "
                        "RLBench and CALVIN 25)")
    p.add_argument("--seeds", type=natural_list, default=[0], help="comma-separated evaluation seeds, e.g. 0,1,2")
    p.add_argument("--out", help="report folder (default: CKPT/eval_BENCHMARK)")
    p.add_argument("--workers", type=int, default=1, help="parallel rollout processes per task (Meta-World)")
    p.add_argument("--batch-episodes", type=int, default=METAWORLD_BATCH_EPISODES,
                   help=f"Meta-World: episodes run in lockstep with their plans predicted in one batch (default "
                        f"{METAWORLD_BATCH_EPISODES}; 1 = one at a time; the oracle always runs one at a time)")
    p.add_argument("--replan-every", type=int,
                   help="env steps between predictions (default: Meta-World horizon/2; CALVIN the whole plan, one "
                        "env step per pose; the ceiling replans as often)")
    p.add_argument("--videos", type=int, default=0, help="record this many episodes per task")
    p.add_argument("--videos-of", choices=("first", "failures"), default="first",
                   help="Meta-World: film the first --videos episodes (every step rendered), or the first --videos "
                        "that fail (the frames the policy planned from, kept only for failed episodes: no extra "
                        "rendering; the file name says the phase each ended in)")
    p.add_argument("--video-format", choices=("gif", "mp4"), default="gif")
    p.add_argument("--max-steps", type=int, help="Meta-World: episode step limit (default 500); CALVIN: steps per subtask (default 360)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--precision", choices=PRECISION_CHOICES, default="fp32",
                   help="fp32 (default), bf16 autocast, or auto: bf16 where the device multiplies it natively")
    p.add_argument("--sampler", choices=("ddpm", "ddim", "dpmsolver"))
    p.add_argument("--num-inference-steps", type=int)
    p.add_argument("--compile", action="store_true",
                   help="torch.compile the policy (backbone and expert; the first prediction compiles: ~1 min on CPU)")
    p.add_argument("--dataset-dir", help="CALVIN: the data set split (its .hydra config builds the env)")
    p.add_argument("--calvin-protocol", choices=("tasks", "chains"), default="tasks",
                   help="CALVIN: 'tasks' = the paper's per-task trials (--episodes trials per task, default 25); "
                        "'chains' = CALVIN's long-horizon protocol (--episodes sequences of 5 subtasks, default 1000)")
    p.add_argument("--initial-states", choices=("calvin", "store"), default="calvin",
                   help="CALVIN tasks protocol: trials start from CALVIN's evaluation sequences (default) or from the "
                        "start states of the checkpoint's training demos")
    p.add_argument("--instructions",
                   help="CALVIN: instructions per task id, a JSON {task: text} or CALVIN's annotation YAML "
                        "(default: calvin_models' validation annotations, then the training store's)")
    p.set_defaults(func=run_eval)


def main_eval_args(argv: list[str]) -> argparse.Namespace:
    """Parse ``patchalign eval`` arguments (for Python callers and tests)."""
    parser = argparse.ArgumentParser(prog="patchalign")
    register(parser.add_subparsers(dest="command"))
    return parser.parse_args(["eval", *argv])
