"""Roofline floor of a training step and a prediction: the model's FLOPs over this machine's peak.

Answers "how fast could a step be here at best?": it counts the matrix FLOPs (matmuls,
convolutions, attention; ``torch.utils.flop_counter``) of one training step and of one
prediction at a policy configuration, measures the machine's best fp32 and bf16 throughput
on large matmuls and on a large convolution (medians of repeats; the best shape counts), and
divides. Elementwise work, memory traffic and per-op overhead are left out, so the floor is a
lower bound no implementation of the same model can beat on this machine::

    .venv/bin/python benchmarks/roofline.py --config rlbench --batch 8 --threads 2 \\
        --out benchmarks/results/speed-rlbench-targets/a7c6327/roofline_rlbench.json

Counted after one warm-up step, as a training loop runs: the frozen language encoder's
per-sentence cache is filled (the text tower is not part of a step), the PointNet's
activation-checkpointing recomputation is (it is real work).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from patchalign.atomic import write_json_atomic
from patchalign.speed.inputs import bench_config, make_optimizer, synthetic_batch, train_step
from patchalign.speed.timing import load_average, time_interleaved

# Sub-modules reported separately (FlopCounterMode names modules by class path).
PARTS = {
    "frozen CLIP RN50": "VisionEncoder.backbone",
    "pyramid level": "VisionEncoder.pyramid",
    "region PointNet (incl. recomputation)": "SceneFusion.regions.pointnet",
}


def _median_time(fn, repeats: int) -> float:
    return time_interleaved({"fn": fn}, repeats, warmup=2)["fn"]["median"]


def machine_peak(repeats: int) -> dict[str, dict[str, float]]:
    """Median throughput (TFLOP/s) of large matmuls and one large convolution, fp32 and bf16."""
    results: dict[str, dict[str, float]] = {}
    with torch.no_grad():
        for dtype, label in ((torch.float32, "fp32"), (torch.bfloat16, "bf16")):
            rows = {}
            for m, k, n in ((4096, 1024, 1024), (2048, 2048, 2048), (32768, 128, 128)):
                a, b = torch.randn(m, k, dtype=dtype), torch.randn(k, n, dtype=dtype)
                rows[f"matmul {m}x{k}x{n}"] = 2 * m * k * n / _median_time(lambda: a @ b, repeats) / 1e12
            # The RN50 layer-3 3x3 convolution at batch 8 (256 channels, 32x32), channels_last.
            conv = torch.nn.Conv2d(256, 256, 3, padding=1, bias=False).to(dtype).to(memory_format=torch.channels_last)
            x = torch.randn(8, 256, 32, 32, dtype=dtype).contiguous(memory_format=torch.channels_last)
            rows["conv 3x3 256ch b8 32x32"] = 2 * 8 * 32 * 32 * 256 * 256 * 9 / _median_time(lambda: conv(x), repeats) / 1e12
            results[label] = rows
    return results


def count_flops(fn) -> tuple[float, dict[str, float]]:
    counter = FlopCounterMode(display=False, depth=None)
    with counter:
        fn()
    per_module = {name: float(sum(ops.values())) for name, ops in counter.get_flop_counts().items()}
    return float(counter.get_total_flops()), per_module


def model_flops(config_name: str, fusion: str | None, batch: int) -> dict[str, object]:
    from patchalign.policy.modeling import PatchAlignPolicy

    config = bench_config(config_name)
    if fusion:
        config = config.replace(fusion=fusion)
    policy = PatchAlignPolicy(config)
    policy.train()
    optimizer = make_optimizer(policy)
    data = synthetic_batch(config, batch, seed=batch)
    train_step(policy, optimizer, data, "fp32")  # warm-up: fills the language cache
    total, per_module = count_flops(lambda: train_step(policy, optimizer, data, "fp32"))
    parts = {label: per_module.get(name, 0.0) for label, name in PARTS.items()}
    parts["everything else (expert, fusion, losses; forward + backward)"] = total - sum(parts.values())

    policy.eval()
    one = synthetic_batch(config, 1, seed=1, with_action=False)
    policy.predict_action(one, sampler="ddim", num_inference_steps=5)
    encode_total, _ = count_flops(lambda: policy.encode(one))
    with torch.no_grad():
        ctx = policy.encode(one)
        trajectory = torch.randn(1, config.horizon, 9)
        step_total, _ = count_flops(lambda: policy.expert.denoise(trajectory, torch.full((1,), 10), ctx))
    return {"fusion": config.fusion, "batch": batch, "train_step_flops": total, "train_parts": parts,
            "predict_encode_flops": encode_total, "predict_denoise_step_flops": step_total}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="rlbench")
    parser.add_argument("--fusions", default="patchalign,baseline", help="comma-separated fusion variants")
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=9, help="timed runs per peak measurement")
    parser.add_argument("--targets", default="fp32=0.70,bf16=0.50",
                        help="training-step targets in seconds, PRECISION=S,...")
    parser.add_argument("--out", default="benchmarks/results/roofline.json")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    targets = {k: float(v) for k, v in (item.split("=") for item in args.targets.split(",") if item)}
    load_start = load_average()
    peak = machine_peak(args.repeats)
    best = {precision: max(rows.values()) for precision, rows in peak.items()}
    models = [model_flops(args.config, f, args.batch) for f in args.fusions.split(",") if f]

    lines = [f"machine peak (TFLOP/s, median of {args.repeats}, {args.threads} threads):"]
    for precision, rows in peak.items():
        lines.append(f"  {precision}: " + ", ".join(f"{k} {v:.3f}" for k, v in rows.items()) + f"  -> best {best[precision]:.3f}")
    lines += ["", "| fusion | part | GFLOP per step | fp32 floor | bf16 floor |", "|---|---|---:|---:|---:|"]
    for m in models:
        for part, flops in [("training step b%d (total)" % m["batch"], m["train_step_flops"]), *m["train_parts"].items()]:
            lines.append(f"| {m['fusion']} | {part} | {flops / 1e9:.1f} | {flops / best['fp32'] / 1e12:.3f} s | "
                         f"{flops / best['bf16'] / 1e12:.3f} s |")
        for part, flops in (("predict b1: encode", m["predict_encode_flops"]),
                            ("predict b1: one denoising step", m["predict_denoise_step_flops"])):
            lines.append(f"| {m['fusion']} | {part} | {flops / 1e9:.2f} | {flops / best['fp32'] / 1e12 * 1e3:.1f} ms | "
                         f"{flops / best['bf16'] / 1e12 * 1e3:.1f} ms |")
    lines.append("")
    for m in models:
        for precision, target in targets.items():
            floor = m["train_step_flops"] / best[precision] / 1e12
            verdict = "below the floor: unreachable here" if target < floor else f"{floor / target:.0%} of the target"
            lines.append(f"{m['fusion']}: {precision} training-step target {target:.2f} s vs floor {floor:.3f} s -> {verdict}")
    table = "\n".join(lines)
    print(table)
    write_json_atomic(Path(args.out), {
        "config": args.config, "threads": args.threads, "peak_tflops": peak, "best_tflops": best, "models": models,
        "targets_s": targets, "table": table, "load": [load_start, load_average()],
        "command": " ".join(["benchmarks/roofline.py", *(sys.argv[1:] if argv is None else argv)]),
        "finished": time.strftime("%Y-%m-%d %H:%M:%S"),
    })
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
