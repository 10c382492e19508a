"""``patchalign bench``: what a training step, a prediction and the point ops cost.

    patchalign bench [--config rlbench|metaworld|smoke|FILE.json] [--what train,predict,points,memory,profile]
                     [--repeats N] [--warmup N] [--threads 2] [--out benchmarks/results/speed.json]

Measures, on synthetic inputs at a policy configuration (default: the paper's RLBench setup,
``PolicyConfig()`` with random CLIP weights — 256² images, C = 120, 100 DDPM steps, nhist 3,
one camera, keypose):

- ``train``: one optimiser step (forward + backward + Adam) per batch size, fp32 and bf16
  autocast, on the full model and with precomputed frozen backbone features (what the feature
  cache of ``patchalign.train.feature_cache`` removes from a step);
- ``predict``: ``predict_action`` latency at batch 1 for the full DDPM chain and DDIM at fewer
  steps, fp32 and bf16; the full chain with ``reuse_context=False`` (the scene re-encoded at
  every step: what encoding once saves); the encoding and one denoising step alone; batched
  prediction (per-sample latency at B > 1);
- ``points``: the geometry calls of the policy (random subset, FPS 4096 -> 1024 centers,
  kNN k = 32, patch -> nearest center, context FPS), library and pure-torch backends;
- ``memory``: peak RSS of a training step, one fresh subprocess per batch size
  (``ru_maxrss``, and the high-water mark of the step alone), plus CUDA peak memory on a GPU;
- ``profile``: wall time per module (backbone, pyramid, regions, fusion, language, expert
  context, denoising, backward, optimiser) of one training step and of predictions, and
  torch.profiler's top-op tables.

Every figure is the median of ``--repeats`` runs after ``--warmup`` runs. Variants that are
compared run interleaved (one call of each per round, the order rotating), so load from other
users of a shared CPU falls on all of them alike; the 1-minute load average is recorded with
each group. Compare rows of one run, as ratios. Results: a table on stdout and JSON (written
atomically) at ``--out``.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Callable


from patchalign.apps.arguments import positive_int_list
from patchalign.speed.inputs import NAMED_CONFIGS, PRECISIONS, bench_config
from patchalign.speed.measure import WHATS, format_table, run_benchmarks, write_json_atomic

DEFAULT_OUT = Path("benchmarks/results/speed.json")


def _choice_list(choices: tuple[str, ...]) -> Callable[[str], list[str]]:
    def parse(text: str) -> list[str]:
        values = [v.strip() for v in text.split(",") if v.strip()]
        bad = [v for v in values if v not in choices]
        if bad or not values:
            raise argparse.ArgumentTypeError(f"unknown value(s) {bad or text!r}; choose from {','.join(choices)}")
        return values
    return parse


def run_bench(args: argparse.Namespace) -> int:
    config = bench_config(args.config)
    name = Path(args.config).stem
    if getattr(args, "fusion", None):
        # e.g. "baseline": the 3D Diffuser Actor architecture itself, for a like-for-like comparison
        config = config.replace(fusion=args.fusion)
        name = f"{name}-{args.fusion}"
    out = Path(args.out)
    payload = run_benchmarks(
        config, what=args.what, repeats=args.repeats, warmup=args.warmup, train_batches=args.train_batches,
        precisions=args.precisions, steps=args.steps, predict_batch=args.predict_batch,
        recompute_repeats=args.recompute_repeats, point_batches=args.point_batches,
        memory_batches=args.memory_batches, profile_batch=args.profile_batch, profile_steps=args.profile_steps,
        threads=args.threads, out_dir=out.parent, config_name=name, force_memory=args.force_memory,
        compile_policy=args.compile,
    )
    print()
    print(format_table(payload))
    write_json_atomic(out, payload)
    print(f"\nwrote {out}")
    return 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default="rlbench",
                        help=f"policy configuration: {', '.join(NAMED_CONFIGS)} or a PolicyConfig/TrainConfig JSON "
                             "(backbone weights are always random)")
    parser.add_argument("--fusion", help="override the configuration's fusion variant (e.g. baseline = 3DDA)")
    parser.add_argument("--what", type=_choice_list(WHATS), default=["train", "predict", "points", "memory"],
                        help=f"comma-separated subset of {','.join(WHATS)} (default: train,predict,points,memory)")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per variant (median reported)")
    parser.add_argument("--warmup", type=int, default=1, help="untimed runs per variant first")
    parser.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
    parser.add_argument("--train-batches", type=positive_int_list, default=[8, 32])
    parser.add_argument("--precisions", type=_choice_list(PRECISIONS), default=list(PRECISIONS))
    parser.add_argument("--steps", type=positive_int_list, default=[50, 25, 10, 5], help="DDIM step counts")
    parser.add_argument("--predict-batch", type=int, default=8, help="batch of the batched-prediction rows (1: none)")
    parser.add_argument("--recompute-repeats", type=int, default=3,
                        help="runs of the reuse_context=False chain (slow: it re-encodes at every step; 0: skip)")
    parser.add_argument("--point-batches", type=positive_int_list, default=[1, 8])
    parser.add_argument("--memory-batches", type=positive_int_list, default=[16, 160])
    parser.add_argument("--force-memory", action="store_true",
                        help="run every memory batch even if it is predicted not to fit in available memory")
    parser.add_argument("--compile", action="store_true",
                        help="torch.compile the policy (backbone, expert) before the prediction rows (PatchAlignPolicy.compile_parts)")
    parser.add_argument("--profile-batch", type=int, default=8)
    parser.add_argument("--profile-steps", type=int, default=10, help="DDIM steps of the profiled/batched prediction")
    parser.add_argument("--out", default=str(DEFAULT_OUT), help="JSON results (profile tables go beside it)")


def register(subparsers) -> None:
    parser = subparsers.add_parser("bench", help="time training steps, predictions, point ops and memory",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    parser.set_defaults(func=run_bench)


