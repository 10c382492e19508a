"""Meta-World evaluation time against how many episodes share a predictor call.

``patchalign eval`` runs ``--batch-episodes`` episodes in lockstep (one env each) and predicts the
plans of those that replan on a step in one batch (``envs.runner.run_closed_loop_batch``). This
times the same episodes of one checkpoint at each batch size, alternating the sizes over
``--rounds`` in one process (one torch thread), and reports seconds per episode and per
prediction, the speed-up against batch 1, and the success rate each size gave (each episode samples
from its own generator, so every size plans the same draws; rates differ only by batched
floating-point rounding)::

    python benchmarks/eval_batching.py --checkpoint runs/mw5/checkpoints/00002000 --task push-wall-v3 \\
        --episodes 10 --max-steps 150 --sizes 1,5,10 --rounds 2 --out benchmarks/results/speed-metaworld-eval-batching/push_wall.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--task", default="push-wall-v3")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--max-steps", type=int, default=150)
    p.add_argument("--sizes", default="1,5,10", help="comma-separated --batch-episodes values")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--precision", default="auto")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    from patchalign.atomic import write_json_atomic
    from patchalign.envs.metaworld.evaluate import evaluate_metaworld
    from patchalign.speed.timing import cpu_info, load_average

    torch.set_num_threads(1)
    sizes = [int(s) for s in args.sizes.split(",")]
    rows: dict[int, list[dict]] = {s: [] for s in sizes}
    loads = [load_average()]
    for round_ in range(args.rounds):
        for size in (sizes if round_ % 2 == 0 else sizes[::-1]):
            tic = time.perf_counter()
            results = evaluate_metaworld(
                Path(args.checkpoint), tasks=[args.task], episodes=args.episodes, seeds=[0], replan_every=None,
                workers=1, videos=0, video_dir=None, video_format="gif", device="cpu", precision=args.precision,
                sampler=None, num_inference_steps=None, progress=False, max_steps=args.max_steps,
                batch_episodes=size)
            wall = time.perf_counter() - tic
            run = results["tasks"][args.task]["runs"][0]
            steps = sum(run["steps"])
            rows[size].append({"wall_s": wall, "env_steps": steps, "success": run["success_rate"],
                               "precision": results["meta"]["precision"]})
            loads.append(load_average())
            print(f"round {round_} batch {size}: {wall:.1f} s, {steps} env steps, success {run['success_rate']:.2f}",
                  flush=True)
    base = statistics.median(r["wall_s"] / r["env_steps"] for r in rows[sizes[0]])
    summary = []
    for size in sizes:
        per_step = statistics.median(r["wall_s"] / r["env_steps"] for r in rows[size])
        summary.append({"batch_episodes": size, "seconds_per_env_step": per_step,
                        "seconds_per_episode": statistics.median(r["wall_s"] / args.episodes for r in rows[size]),
                        "speedup_vs_first": base / per_step,
                        "success": [r["success"] for r in rows[size]]})
    payload = {"command": [sys.argv[0], *(argv or sys.argv[1:])], "checkpoint": args.checkpoint, "task": args.task,
               "episodes": args.episodes, "max_steps": args.max_steps, "machine": cpu_info(), "load_average": loads,
               "rounds": {str(k): v for k, v in rows.items()}, "summary": summary}
    write_json_atomic(args.out, payload)
    print("| batch episodes | s per env step | s per episode | speed-up | success per round |")
    print("|---:|---:|---:|---:|---|")
    for s in summary:
        print(f"| {s['batch_episodes']} | {s['seconds_per_env_step']:.3f} | {s['seconds_per_episode']:.1f} | "
              f"{s['speedup_vs_first']:.2f}x | {', '.join(f'{v:.2f}' for v in s['success'])} |")
    print(f"load {loads}; wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
