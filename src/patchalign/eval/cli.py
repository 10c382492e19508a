"""``patchalign eval``: evaluate a checkpoint on Meta-World, RLBench or CALVIN.

    patchalign eval --checkpoint CKPT --benchmark metaworld --tasks reach-v3,push-v3 \\
                    --episodes 20 --seeds 0,1,2 --out DIR [--workers 2] [--videos 2]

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
                # Inductor's modules load now, with the policy, before any simulator's EGL
                # context exists (see _loaded); the compilation itself runs on the first call.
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
    policy already loaded.

    Loading first matters: importing diffusers (and through it triton) after MuJoCo has created
    its EGL context segfaults in libc, so every process builds the policy before any env.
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


def evaluate_metaworld(checkpoint: Path, *, tasks: list[str], episodes: int, seeds: list[int],
                       replan_every: int | None, workers: int, videos: int, video_dir: Path | None,
                       video_format: str, device: str, precision: str, sampler: str | None,
                       num_inference_steps: int | None, progress: bool = True,
                       max_steps: int | None = None, compile_policy: bool = False) -> dict[str, Any]:
    """Success of a checkpoint on Meta-World tasks; results in the report format."""
    import patchalign.policy.modeling  # noqa: F401 - before any EGL context (see _loaded)
    from patchalign.envs.metaworld.rollout import EnvConfig, evaluate_task
    from patchalign.envs.metaworld.tasks import validate_task

    for task in tasks:
        validate_task(task)
    cfg = _train_config(checkpoint)
    model = cfg["model"]
    cameras = tuple(cfg.get("data", {}).get("cameras") or ("corner2",))
    horizon = int(model["horizon"])
    replan = replan_every or max(1, horizon // 2)
    env_config = EnvConfig(cameras=cameras, image_size=int(model["image_size"]))
    results: dict[str, Any] = {"benchmark": "metaworld", "checkpoint": str(checkpoint), "seeds": seeds,
                               "tasks": {}, "meta": {"horizon": horizon, "replan_every": replan,
                                                     "cameras": list(cameras), "fusion": model["fusion"],
                                                     "backbone_weights": model["backbone_weights"]}}
    started = time.monotonic()
    for task in tasks:
        rates, details = [], []
        for seed in seeds:
            factory = CheckpointPredictor(str(checkpoint), device=device, precision=precision, sampler=sampler,
                                          num_inference_steps=num_inference_steps, seed=seed,
                                          compile_policy=compile_policy)
            out = evaluate_task(
                functools.partial(_loaded, factory), task, episodes=episodes, seed=seed,
                nhist=int(model["num_history"]), horizon=horizon, replan_every=replan, workers=workers,
                videos=videos if seed == seeds[0] else 0, video_dir=video_dir, video_format=video_format,
                env_config=env_config, device=device, progress=progress,
                **({"max_steps": max_steps} if max_steps else {}),
            )
            rates.append(float(out["success_rate"]))
            details.append(out)
        results["tasks"][task] = {"successes": rates, "episodes": episodes, "runs": details}
        log.info("%s: success %s", task, rates)
    results["meta"]["wall_seconds"] = round(time.monotonic() - started, 1)
    return results


def run_eval(args: argparse.Namespace) -> int:
    from patchalign.eval.report import write_report

    folder = checkpoint_folder(args.checkpoint, best=args.best)
    seeds = [int(s) for s in str(args.seeds).split(",") if s != ""]
    tasks = [t for t in (args.tasks or "").split(",") if t]
    out = Path(args.out or (folder / f"eval_{args.benchmark}"))
    if args.benchmark == "metaworld":
        if not tasks:
            raise SystemExit("--tasks is required for Meta-World (e.g. --tasks reach-v3,push-v3)")
        results = evaluate_metaworld(
            folder, tasks=tasks, episodes=args.episodes, seeds=seeds, replan_every=args.replan_every,
            workers=args.workers, videos=args.videos, video_dir=out / "videos" if args.videos else None,
            video_format=args.video_format, device=args.device, precision=args.precision,
            sampler=args.sampler, num_inference_steps=args.num_inference_steps, max_steps=args.max_steps,
            compile_policy=args.compile,
        )
    elif args.benchmark == "rlbench":
        from patchalign.eval.rlbench import RLBenchEvalConfig, evaluate_rlbench

        model = _train_config(folder)["model"]
        config = RLBenchEvalConfig(**({"tasks": tuple(tasks)} if tasks else {}), episodes_per_task=args.episodes,
                                   nhist=int(model["num_history"]),
                                   image_size=(int(model["image_size"]),) * 2)
        predictor = CheckpointPredictor(str(folder), device=args.device, precision=args.precision,
                                        sampler=args.sampler, num_inference_steps=args.num_inference_steps,
                                        compile_policy=args.compile)
        results = evaluate_rlbench(predictor, config, seeds=seeds, checkpoint=str(folder))
    else:
        from patchalign.eval.calvin import CalvinEvalConfig, evaluate_calvin

        cfg = _train_config(folder)
        model = cfg["model"]
        instructions = {}
        store = cfg.get("data", {}).get("store")
        if store and Path(store).exists():
            from patchalign.data import EpisodeStore
            from patchalign.data.readers.calvin import instructions_of_store_tasks

            instructions = instructions_of_store_tasks(EpisodeStore.open(store))
        config = CalvinEvalConfig(**({"tasks": tuple(tasks)} if tasks else {}), trials_per_task=args.episodes,
                                  nhist=int(model["num_history"]), image_size=(int(model["image_size"]),) * 2,
                                  instructions=instructions, dataset_dir=args.dataset_dir)
        predictor = CheckpointPredictor(str(folder), device=args.device, precision=args.precision,
                                        sampler=args.sampler, num_inference_steps=args.num_inference_steps,
                                        compile_policy=args.compile)
        results = evaluate_calvin(predictor, config, seeds=seeds, checkpoint=str(folder))
    paths = write_report(results, out, title=f"{args.benchmark}: {folder.name}")
    print((out / "results.md").read_text())
    print(f"wrote {', '.join(str(p) for p in paths.values())}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("eval", help="evaluate a checkpoint on a benchmark",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, help="run folder or checkpoint folder")
    p.add_argument("--best", action="store_true", help="use the run's checkpoints/best")
    p.add_argument("--benchmark", choices=("metaworld", "rlbench", "calvin"), default="metaworld")
    p.add_argument("--tasks", help="comma-separated task names (RLBench/CALVIN: default the paper's)")
    p.add_argument("--episodes", type=int, default=20, help="episodes per task and seed")
    p.add_argument("--seeds", default="0", help="comma-separated evaluation seeds, e.g. 0,1,2")
    p.add_argument("--out", help="report folder (default: CKPT/eval_BENCHMARK)")
    p.add_argument("--workers", type=int, default=1, help="parallel rollout processes per task (Meta-World)")
    p.add_argument("--replan-every", type=int, help="env steps between predictions (default: horizon/2)")
    p.add_argument("--videos", type=int, default=0, help="record this many episodes per task")
    p.add_argument("--video-format", choices=("gif", "mp4"), default="gif")
    p.add_argument("--max-steps", type=int, help="Meta-World: episode step limit (default 500)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--precision", choices=("fp32", "bf16"), default="fp32")
    p.add_argument("--sampler", choices=("ddpm", "ddim", "dpmsolver"))
    p.add_argument("--num-inference-steps", type=int)
    p.add_argument("--compile", action="store_true",
                   help="torch.compile the policy (backbone and expert; the first prediction compiles: ~1 min on CPU)")
    p.add_argument("--dataset-dir", help="CALVIN: the data set split (its .hydra config builds the env)")
    p.set_defaults(func=run_eval)


def main_eval_args(argv: list[str]) -> argparse.Namespace:
    """Parse ``patchalign eval`` arguments (for Python callers and tests)."""
    parser = argparse.ArgumentParser(prog="patchalign")
    register(parser.add_subparsers(dest="command"))
    return parser.parse_args(["eval", *argv])
