"""``patchalign eval``: evaluate a checkpoint on Meta-World, RLBench or CALVIN.

    patchalign eval --checkpoint CKPT --benchmark metaworld --tasks reach-v3,push-v3 \\
                    --episodes 20 --seeds 0,1,2 --out DIR [--workers 2] [--videos 2]
    patchalign eval --oracle --preset metaworld_cpu --benchmark metaworld --tasks medium \\
                    --episodes 20 --seeds 0 --out DIR         # the closed-loop ceiling
    patchalign eval --checkpoint CKPT --benchmark calvin --dataset-dir SPLIT     # 6 tasks x 25
    patchalign eval --checkpoint CKPT --benchmark calvin --dataset-dir SPLIT \
                    --calvin-protocol chains --episodes 1000                   # CALVIN's chains

Writes ``results.json``, ``results.md`` and ``results.png`` into ``--out`` (the same report
for every benchmark). The checkpoint may be a run folder (its ``checkpoints/last``, or
``checkpoints/best`` with ``--best``) or a checkpoint folder.
"""

from __future__ import annotations

import argparse
import functools
import json
import logging
import time
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

# 3D Diffusion Policy's Meta-World protocol: 20 test episodes per task and seed.
METAWORLD_EPISODES = 20


class CheckpointPredictor:
    """Picklable ``batch -> (B, L, 8)`` predictor that loads a checkpoint on first use.

    Each evaluation worker process builds its own copy (the policy is never pickled).
    """

    def __init__(self, checkpoint: str, *, device: str = "cpu", sampler: str | None = None,
                 num_inference_steps: int | None = None, precision: str = "fp32", seed: int = 0,
                 compile_policy: bool = False):
        self.checkpoint = str(checkpoint)
        self.device = device
        self.compile_policy = compile_policy
        self.overrides = {k: v for k, v in (("sampler", sampler), ("num_inference_steps", num_inference_steps))
                          if v is not None}
        self.precision = precision
        self.seed = seed
        self._policy = None
        self._generator = None

    @property
    def policy(self):
        if self._policy is None:
            from patchalign.policy.modeling import PatchAlignPolicy

            self._policy = PatchAlignPolicy.from_pretrained(self.checkpoint, map_location=self.device,
                                                            **self.overrides).eval()
            if self.compile_policy:
                # Inductor's modules load with the policy; the compilation runs on the first call.
                import torch._inductor.compile_fx  # noqa: F401

                self._policy.compile_parts()
            import torch

            self._generator = torch.Generator(device=self.device).manual_seed(self.seed)
        return self._policy

    def __call__(self, batch: dict[str, Any]):
        import contextlib

        import torch

        policy = self.policy
        autocast = (torch.autocast(device_type=torch.device(self.device).type, dtype=torch.bfloat16)
                    if self.precision == "bf16" else contextlib.nullcontext())
        with autocast:
            return policy.predict_action(batch, generator=self._generator).float()

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_policy": None, "_generator": None}


def _loaded(predictor: "CheckpointPredictor") -> "CheckpointPredictor":
    """A picklable factory: ``functools.partial(_loaded, predictor)()`` is the predictor, with its
    policy already loaded (each rollout worker loads its own copy once, before its episodes).
    The GL import order is the env factories' job (:mod:`patchalign.envs.gl_order`).
    """
    predictor.policy  # noqa: B018 - loads the checkpoint (and its imports) now
    return predictor


def checkpoint_folder(path: str, *, best: bool = False) -> Path:
    from patchalign.train.checkpoint import checkpoints_dir, resolve_checkpoint

    if best:
        candidate = checkpoints_dir(Path(path)) / "best"
        if candidate.exists():
            return candidate.resolve()
        log.warning("%s has no checkpoints/best; using the last checkpoint", path)
    folder = Path(path)
    if (folder / "config.json").is_file() and (folder / "model.safetensors").is_file():
        return folder.resolve()  # a saved policy (save_pretrained) or a checkpoint folder
    return resolve_checkpoint(path)


def _train_config(folder: Path) -> dict[str, Any]:
    meta = json.loads((folder / "config.json").read_text())
    return meta.get("train_config") or {"model": meta["config"], "data": {}}


def evaluate_metaworld(checkpoint: Path | None, *, tasks: list[str], episodes: int, seeds: list[int],
                       replan_every: int | None, workers: int, videos: int, video_dir: Path | None,
                       video_format: str, device: str, precision: str, sampler: str | None,
                       num_inference_steps: int | None, progress: bool = True,
                       max_steps: int | None = None, compile_policy: bool = False,
                       oracle_config: dict[str, Any] | None = None) -> dict[str, Any]:
    """Success of a checkpoint on Meta-World tasks; results in the report format.

    With ``checkpoint=None`` and ``oracle_config`` (a train config dict, e.g. a preset's), the
    closed-loop ceiling is evaluated instead: :class:`~patchalign.envs.metaworld.oracle.ExpertOracle`
    returning that config's training target, through the same rollout and report.
    """
    from patchalign.envs.metaworld.rollout import EnvConfig, evaluate_task
    from patchalign.envs.metaworld.tasks import validate_task

    for task in tasks:
        validate_task(task)
    if (checkpoint is None) == (oracle_config is None):
        raise ValueError("evaluate_metaworld needs exactly one of checkpoint and oracle_config")
    cfg = _train_config(checkpoint) if checkpoint is not None else oracle_config
    model = cfg["model"]
    cameras = tuple(cfg.get("data", {}).get("cameras") or ("corner2",))
    horizon = int(model["horizon"])
    replan = replan_every or max(1, horizon // 2)
    env_config = EnvConfig(cameras=cameras, image_size=int(model["image_size"]))
    from patchalign.envs.metaworld.controller import controller_for_target

    target = _oracle_target(cfg) if oracle_config is not None else cfg.get("data", {}).get("trajectory_target", "measured")
    controller = controller_for_target(target)
    meta: dict[str, Any] = {"horizon": horizon, "replan_every": replan, "cameras": list(cameras),
                            "trajectory_target": target, "gripper": controller.gripper}
    if oracle_config is None:
        meta.update(fusion=model["fusion"], backbone_weights=model["backbone_weights"])
    else:
        meta.update(predictor="oracle")
    results: dict[str, Any] = {"benchmark": "metaworld", "checkpoint": str(checkpoint) if checkpoint else "oracle",
                               "seeds": seeds, "tasks": {}, "meta": meta}
    started = time.monotonic()
    for task in tasks:
        rates, details = [], []
        for seed in seeds:
            if oracle_config is None:
                factory = functools.partial(_loaded, CheckpointPredictor(
                    str(checkpoint), device=device, precision=precision, sampler=sampler,
                    num_inference_steps=num_inference_steps, seed=seed, compile_policy=compile_policy))
            else:
                from patchalign.envs.metaworld.oracle import ExpertOracle

                factory = functools.partial(ExpertOracle, horizon=horizon, target=target)
            out = evaluate_task(
                factory, task, episodes=episodes, seed=seed,
                nhist=int(model["num_history"]), horizon=horizon, replan_every=replan, workers=workers,
                videos=videos if seed == seeds[0] else 0, video_dir=video_dir, video_format=video_format,
                env_config=env_config, device=device, progress=progress, controller=controller,
                **({"max_steps": max_steps} if max_steps else {}),
            )
            if oracle_config is not None:
                # The ceiling cannot beat the expert it rolls forward: its own success on the
                # same episodes (render-free, ~1 ms a step) says which failures are the expert's.
                out["expert_successes"] = _expert_successes(task, out["seeds"], max_steps)
            rates.append(float(out["success_rate"]))
            details.append(out)
        results["tasks"][task] = {"successes": rates, "episodes": episodes, "runs": details}
        log.info("%s: success %s", task, rates)
    results["meta"]["wall_seconds"] = round(time.monotonic() - started, 1)
    return results


def _expert_successes(task: str, seeds: list[int], max_steps: int | None) -> int:
    from patchalign.envs.metaworld.collect import expert_success_step
    from patchalign.envs.metaworld.env import MAX_EPISODE_STEPS, MetaWorldEnv
    from patchalign.envs.metaworld.tasks import expert_policy

    expert = expert_policy(task)
    with MetaWorldEnv(task, render=False, max_steps=max_steps or MAX_EPISODE_STEPS) as env:
        return sum(expert_success_step(env, expert, seed) is not None for seed in seeds)


def _oracle_target(cfg: dict[str, Any]) -> str:
    """The trajectory target rule of a train config dict (what the oracle must return)."""
    data = cfg.get("data", {})
    if data.get("mode", "keypose") != "trajectory" or data.get("trajectory_to_keyframe"):
        raise ValueError("the Meta-World oracle evaluates trajectory-mode targets (data.mode='trajectory', "
                         "without trajectory_to_keyframe)")
    return data.get("trajectory_target", "measured")


def _oracle_train_config(args: argparse.Namespace) -> dict[str, Any]:
    from patchalign.train.config import TrainConfig, apply_overrides, load_preset

    if args.preset and args.config:
        raise SystemExit("--oracle takes --preset or --config, not both")
    if args.config:
        config = TrainConfig.load(args.config)
    else:
        config = load_preset(args.preset or "metaworld_cpu")
    if args.set:
        config = apply_overrides(config, args.set)
    return config.to_dict()


def _calvin_instructions(args: argparse.Namespace, train_config: dict[str, Any]) -> dict[str, str]:
    """CALVIN's validation annotations, overridden by the training store's, overridden by --instructions."""
    from patchalign.eval.calvin import calvin_validation_instructions, first_instructions, load_instructions

    instructions = dict(calvin_validation_instructions() or {})
    store = train_config.get("data", {}).get("store")
    if store and Path(store).exists():
        from patchalign.data import EpisodeStore
        from patchalign.data.readers.calvin import instructions_of_store_tasks

        instructions.update(first_instructions(instructions_of_store_tasks(EpisodeStore.open(store))))
    if args.instructions:
        instructions.update(load_instructions(args.instructions))
    return instructions


def _evaluate_calvin_cli(args: argparse.Namespace, folder: Path, tasks: list[str], seeds: list[int]) -> dict[str, Any]:
    from patchalign.eval.calvin import (
        CalvinEvalConfig,
        evaluate_calvin,
        evaluate_calvin_chains,
        initial_states_from_store,
        validate_dataset_dir,
    )

    validate_dataset_dir(args.dataset_dir)  # before minutes of CALVIN's sequence search
    cfg = _train_config(folder)
    model = cfg["model"]
    chains = args.calvin_protocol == "chains"
    trials = {"trials_per_task": args.episodes} if args.episodes and not chains else {}
    if args.max_steps:
        trials["max_steps"] = args.max_steps
    config = CalvinEvalConfig(**({"tasks": tuple(tasks)} if tasks else {}), **trials,
                              nhist=int(model["num_history"]), image_size=(int(model["image_size"]),) * 2,
                              instructions=_calvin_instructions(args, cfg), dataset_dir=args.dataset_dir)
    if not chains:
        config.require_instructions(config.task_ids)
    predictor = CheckpointPredictor(str(folder), device=args.device, precision=args.precision,
                                    sampler=args.sampler, num_inference_steps=args.num_inference_steps,
                                    compile_policy=args.compile)
    if chains:
        return evaluate_calvin_chains(predictor, config, num_sequences=args.episodes or 1000, seeds=seeds,
                                      checkpoint=str(folder))
    initial_states = None
    if args.initial_states == "store":
        from patchalign.data import EpisodeStore

        store = cfg.get("data", {}).get("store")
        if not store or not Path(store).exists():
            raise SystemExit(f"--initial-states store: the checkpoint's training store {store!r} is not here")
        initial_states = initial_states_from_store(EpisodeStore.open(store), list(config.task_ids), config.trials_per_task)
    return evaluate_calvin(predictor, config, initial_states=initial_states, seeds=seeds, checkpoint=str(folder))


def run_eval(args: argparse.Namespace) -> int:
    from patchalign.eval.report import write_report

    seeds = [int(s) for s in str(args.seeds).split(",") if s != ""]
    tasks = [t for t in (args.tasks or "").split(",") if t]
    if args.oracle:
        if args.checkpoint:
            raise SystemExit("--oracle evaluates the expert's training target: give no --checkpoint")
        if args.benchmark != "metaworld":
            raise SystemExit("--oracle is available for --benchmark metaworld (it needs the scripted experts)")
        folder = None
        out = Path(args.out or "eval_metaworld_oracle")
    else:
        if not args.checkpoint:
            raise SystemExit("--checkpoint is required (or --oracle for the closed-loop ceiling)")
        folder = checkpoint_folder(args.checkpoint, best=args.best)
        out = Path(args.out or (folder / f"eval_{args.benchmark}"))
    if args.benchmark == "metaworld":
        from patchalign.envs.metaworld.tasks import parse_task_list

        if not tasks:
            raise SystemExit("--tasks is required for Meta-World (e.g. --tasks reach-v3,push-v3)")
        tasks = list(parse_task_list(args.tasks))
        results = evaluate_metaworld(
            folder, oracle_config=_oracle_train_config(args) if args.oracle else None, tasks=tasks,
            episodes=args.episodes or METAWORLD_EPISODES, seeds=seeds, replan_every=args.replan_every,
            workers=args.workers, videos=args.videos, video_dir=out / "videos" if args.videos else None,
            video_format=args.video_format, device=args.device, precision=args.precision,
            sampler=args.sampler, num_inference_steps=args.num_inference_steps, max_steps=args.max_steps,
            compile_policy=args.compile,
        )
    elif args.benchmark == "rlbench":
        from patchalign.eval.rlbench import RLBenchEvalConfig, evaluate_rlbench

        model = _train_config(folder)["model"]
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
                   help="Meta-World: evaluate the closed-loop ceiling instead of a checkpoint: a perfect learner "
                        "of the training target of --preset/--config (the scripted expert rolled forward in a "
                        "branch of the simulation at every replan)")
    p.add_argument("--preset", help="--oracle: the preset whose training target is evaluated (default metaworld_cpu)")
    p.add_argument("--config", help="--oracle: a train config JSON instead of a preset")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="--oracle: override a field of the preset (repeatable)")
    p.add_argument("--best", action="store_true", help="use the run's checkpoints/best")
    p.add_argument("--benchmark", choices=("metaworld", "rlbench", "calvin"), default="metaworld")
    p.add_argument("--tasks", help="comma-separated task names (RLBench/CALVIN: default the paper's)")
    p.add_argument("--episodes", type=int,
                   help=f"episodes per task and seed (default: the protocol's, Meta-World {METAWORLD_EPISODES}, "
                        "RLBench and CALVIN 25)")
    p.add_argument("--seeds", default="0", help="comma-separated evaluation seeds, e.g. 0,1,2")
    p.add_argument("--out", help="report folder (default: CKPT/eval_BENCHMARK)")
    p.add_argument("--workers", type=int, default=1, help="parallel rollout processes per task (Meta-World)")
    p.add_argument("--replan-every", type=int, help="env steps between predictions (default: horizon/2)")
    p.add_argument("--videos", type=int, default=0, help="record this many episodes per task")
    p.add_argument("--video-format", choices=("gif", "mp4"), default="gif")
    p.add_argument("--max-steps", type=int, help="Meta-World: episode step limit (default 500); CALVIN: steps per subtask (default 360)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--precision", choices=("fp32", "bf16"), default="fp32")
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
