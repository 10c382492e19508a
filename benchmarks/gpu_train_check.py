"""The paper-scale training path on one GPU: steps/s, samples/s and peak memory of ``Trainer``.

The paper trains on 4×A100 at a global batch of 160 (40 per GPU). This measures what one lent
GPU does with the ``rlbench_single_view`` preset (256² front camera, keypose mode, C = 120, 3DDA's
rescale augmentation, so the CLIP backbone runs live in every step) under bf16 autocast, at a
per-GPU batch of 40 (one of the paper's four processes) and 160 (the whole global batch on one
GPU), on synthetic scenes (no data set and no model hub on a lent machine: random CLIP weights,
which cost the same arithmetic as OpenAI's). Each batch size trains in a fresh subprocess through
the real ``Trainer`` (data loading, augmentation, forward, backward, clipping, Adam, EMA), so its
peak memory is its own::

    python benchmarks/gpu_train_check.py --out benchmarks/results/gpu_train_check.json
    python benchmarks/gpu_train_check.py --device cpu --image-size 64 --batches 2,4 --steps 3 \\
        --warmup 1 --episodes 4 --out /tmp/check.json          # the same path on a CPU, tiny

Reported per batch size (medians over the timed steps, after ``--warmup`` untimed ones): step
time, steps/s, samples/s, peak allocated and reserved CUDA memory (``torch.cuda.max_memory_*``;
on a CPU the process's peak RSS), and the GPU's name and memory. The whole check is sized to
finish in about 8 minutes on an H100 (``--time-limit`` stops a batch size early and says so).
Output format: BENCHMARKS.md, "Paper-scale training on one GPU".
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
# The synthetic scenes' table and boxes (patchalign.data.synthetic) lie outside GNFactor's RLBench
# box; the smoke preset's bounds hold them. The bounds change no arithmetic of a step.
SYNTHETIC_WORKSPACE = ("model.workspace_lower=[-0.6,-0.6,-0.1]", "model.workspace_upper=[0.6,0.6,0.6]")


def machine(device: str) -> dict[str, Any]:
    import torch

    from patchalign.speed.timing import cpu_info

    info: dict[str, Any] = {"cpu": cpu_info(), "torch": torch.__version__}
    if device.startswith("cuda") and torch.cuda.is_available():
        props = torch.cuda.get_device_properties(0)
        info.update(gpu=props.name, gpu_memory_gib=round(props.total_memory / 2**30, 1),
                    cuda=torch.version.cuda, bf16=torch.cuda.is_bf16_supported())
    return info


def worker(args: argparse.Namespace, batch: int) -> dict[str, Any]:
    """Train ``warmup + steps`` steps at ``batch`` in this process and measure them."""
    import logging

    import torch

    from patchalign.data import make_synthetic_store
    from patchalign.train.config import apply_overrides, load_preset
    from patchalign.train.trainer import Trainer

    logging.basicConfig(level=logging.WARNING)
    work = Path(args.work)
    store = work / "store"
    if not store.exists():
        make_synthetic_store(store, episodes=args.episodes, image_size=args.image_size, seed=0, mode="keyframe")
    total = args.warmup + args.steps
    config = apply_overrides(load_preset("rlbench_single_view"), [
        f"data.store={json.dumps(str(store))}", f"model.image_size={args.image_size}",
        'model.backbone_weights="random"', *SYNTHETIC_WORKSPACE, f"optim.batch_size={batch}", f"max_steps={total}",
        f'precision="{args.precision}"', f'device="{args.device}"', "log_every=1", "progress=false",
        f"val_every={total + 1}", f"checkpoint_every={total + 1}", "data.val_fraction=0.0",
        f"data.num_workers={args.num_workers}", f"time_budget_minutes={args.time_limit / 60}",
        *args.set,
    ])
    cuda = config.device.startswith("cuda") or (config.device == "auto" and torch.cuda.is_available())
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    trainer = Trainer(config, work / f"run_b{batch}")
    started = time.perf_counter()
    summary = trainer.fit()
    wall = time.perf_counter() - started
    rows = [json.loads(line) for line in (work / f"run_b{batch}" / "metrics.jsonl").read_text().splitlines()]
    times = [r["train/step_time_s"] for r in rows if "train/step_time_s" in r and r["step"] > args.warmup]
    if not times:
        raise SystemExit(f"batch {batch}: no step after the {args.warmup} warm-up steps within "
                         f"--time-limit {args.time_limit} s (stopped at step {summary['step']})")
    step = statistics.median(times)
    result: dict[str, Any] = {
        "batch": batch, "precision": summary["precision"], "steps_timed": len(times), "step_s": step,
        "step_s_min": min(times), "step_s_max": max(times), "steps_per_s": 1 / step, "samples_per_s": batch / step,
        "wall_s": wall, "stopped_by": summary["stopped_by"], "last_step": summary["step"],
        "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
    }
    if cuda:
        result.update(peak_allocated_gib=torch.cuda.max_memory_allocated() / 2**30,
                      peak_reserved_gib=torch.cuda.max_memory_reserved() / 2**30)
    return result


def format_table(payload: dict[str, Any]) -> str:
    m = payload["machine"]
    lines = [f"{m.get('gpu', m['cpu'].get('cpu'))}, torch {m['torch']}, rlbench_single_view at "
             f"{payload['image_size']}², {payload['precision']}",
             "| per-GPU batch | step (s) | steps/s | samples/s | peak allocated (GiB) | peak reserved (GiB) | timed steps |",
             "|---:|---:|---:|---:|---:|---:|---:|"]
    for r in payload["results"]:
        if "error" in r:
            lines.append(f"| {r['batch']} | failed: {r['error']} | | | | | |")
            continue
        alloc = f"{r['peak_allocated_gib']:.2f}" if "peak_allocated_gib" in r else f"(RSS {r['peak_rss_gib']:.2f})"
        reserved = f"{r['peak_reserved_gib']:.2f}" if "peak_reserved_gib" in r else "–"
        lines.append(f"| {r['batch']} | {r['step_s']:.3f} | {r['steps_per_s']:.2f} | {r['samples_per_s']:.1f} | "
                     f"{alloc} | {reserved} | {r['steps_timed']}{'' if r['stopped_by'] == 'max_steps' else ' (time limit)'} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batches", default="40,160", help="comma-separated per-GPU batch sizes")
    p.add_argument("--steps", type=int, default=30, help="timed steps per batch size")
    p.add_argument("--warmup", type=int, default=5, help="untimed steps first (cuDNN autotuning, allocator)")
    p.add_argument("--precision", default="bf16", choices=("bf16", "fp32", "auto"))
    p.add_argument("--device", default="cuda")
    p.add_argument("--image-size", type=int, default=256)
    p.add_argument("--episodes", type=int, default=24, help="synthetic episodes in the store")
    p.add_argument("--num-workers", type=int, default=4, help="data loader processes")
    p.add_argument("--time-limit", type=float, default=180.0, help="seconds of training per batch size at most")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="more TrainConfig overrides")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--worker", type=int, help=argparse.SUPPRESS)
    p.add_argument("--work", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker is not None:
        print("RESULT " + json.dumps(worker(args, args.worker)))
        return 0
    import torch

    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit("--device cuda but no CUDA device is visible; use --device cpu for a dry run")
    results = []
    with tempfile.TemporaryDirectory(prefix="gpu_check_") as work:
        for batch in (int(b) for b in args.batches.split(",")):
            forwarded = [a for a in (argv if argv is not None else sys.argv[1:])]
            cmd = [sys.executable, __file__, *forwarded, "--worker", str(batch), "--work", work]
            env = {**os.environ, "PYTHONPATH": str(REPO / "src")}
            done = subprocess.run(cmd, env=env, capture_output=True, text=True)
            line = next((ln for ln in done.stdout.splitlines() if ln.startswith("RESULT ")), None)
            if done.returncode != 0 or line is None:
                tail = (done.stderr or done.stdout).strip().splitlines()[-3:]
                results.append({"batch": batch, "error": " / ".join(tail) or f"exit {done.returncode}"})
            else:
                results.append(json.loads(line[len("RESULT "):]))
            print(json.dumps(results[-1]), flush=True)
    payload = {"machine": machine(args.device), "image_size": args.image_size, "precision": args.precision,
               "device": args.device, "warmup": args.warmup, "steps": args.steps, "overrides": args.set,
               "results": results}
    from patchalign.atomic import write_json_atomic

    write_json_atomic(args.out, payload)
    print(format_table(payload))
    print(f"wrote {args.out}")
    return 0 if all("error" not in r for r in results) else 1


if __name__ == "__main__":
    raise SystemExit(main())
