"""Time one training step and one ``predict_action`` of the policy on CPU (issue 2, item 7).

A thin entry point to :mod:`patchalign.apps.bench` (the same code as ``patchalign bench``): at the
paper's RLBench configuration it times a training step at batch 8 and 32, fp32 and bf16
autocast, with and without the frozen-feature cache, and ``predict_action`` at batch 1 for the
full 100-step DDPM chain and DDIM at fewer steps; medians of interleaved repeats, a table on
stdout and JSON in ``benchmarks/results/``. Every ``patchalign bench`` option is accepted::

    .venv/bin/python benchmarks/bench_policy.py                      # train + predict, RLBench config
    .venv/bin/python benchmarks/bench_policy.py --what train,predict,points,memory,profile
    .venv/bin/python benchmarks/bench_policy.py --config metaworld --out benchmarks/results/speed_metaworld.json

``--experiment NAME`` instead measures a *proposed* change of the policy against the current
code, in one run, interleaved, on two policies with identical weights (the change is applied
to the second one's module instances only; no policy file is edited); with ``--what memory``
also the peak RSS of a training step at ``--memory-batches``, current vs proposed, each in a
fresh subprocess.

- ``compile``: ``torch.compile`` of the denoising step (``compile_parts(("denoise",))``).
- ``compile-expert``: the same plus the expert's observation encoding (``encode_context``).
- ``compile-policy``: the same plus the frozen backbone with inductor's freezing:
  ``PatchAlignPolicy.compile_parts()``, what ``patchalign eval --compile`` and
  ``patchalign bench --compile`` use.
- ``compile-pointnet``: ``torch.compile`` of the region PointNet (forward and backward).

Experiments that paid were moved into the policy and removed from here; their result files
stay in ``benchmarks/results/``: value padding for the fused SDPA kernel (commit bc1f7c5),
chunked activation checkpointing of the region PointNet (``PolicyConfig.pointnet_checkpoint_chunks``)
and the channels_last frozen backbone (``experiment_pointnet_*``, ``experiment_backbone_channels_last_*``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from patchalign.apps.bench import add_arguments, run_bench

EXPERIMENTS = ("compile", "compile-expert", "compile-policy", "compile-pointnet")


def apply_compile(policy) -> int:
    policy.compile_parts(("denoise",))
    return 1


def apply_compile_expert(policy) -> int:
    policy.compile_parts(("denoise", "encode_context"))  # what TrainConfig.compile compiles
    return 2


def apply_compile_policy(policy) -> int:
    policy.compile_parts()  # what `patchalign eval --compile` compiles
    return 3


def apply_compile_pointnet(policy) -> int:
    import torch

    pointnet = policy.fusion.regions.pointnet
    # The per-chunk body: the chunking/checkpointing wrapper stays eager.
    pointnet._forward = torch.compile(pointnet._forward, dynamic=False)
    return 1


APPLY = {"compile": apply_compile, "compile-expert": apply_compile_expert, "compile-policy": apply_compile_policy,
         "compile-pointnet": apply_compile_pointnet}


def memory_experiment_child(argv: list[str]) -> int:
    """Subprocess body: peak memory of one training step with or without the change."""
    import json

    from patchalign.policy.modeling import PatchAlignPolicy

    parser = argparse.ArgumentParser()
    parser.add_argument("--experiment-memory-child", choices=EXPERIMENTS, required=True)
    parser.add_argument("--config", required=True)
    parser.add_argument("--batch", type=int, required=True)
    parser.add_argument("--proposed", action="store_true")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    from patchalign.speed.inputs import bench_config
    from patchalign.speed.measure import memory_child

    # Reuse memory_child's measurement with the change applied to the policy it builds.
    original_init = PatchAlignPolicy.__init__

    def init(self, *a, **k):
        original_init(self, *a, **k)
        if args.proposed:
            APPLY[args.experiment_memory_child](self)

    PatchAlignPolicy.__init__ = init
    config = bench_config(args.config)
    result = memory_child(config.to_dict(), args.batch, "fp32", 1, "cpu", args.threads)
    result["proposed"] = args.proposed
    print(json.dumps(result))
    return 0


def run_memory_experiment(args: argparse.Namespace) -> list[dict[str, Any]]:
    import json
    import subprocess

    rows = []
    for b in args.memory_batches:
        for proposed in (False, True):
            cmd = [sys.executable, __file__, "--experiment-memory-child", args.experiment, "--config", args.config,
                   "--batch", str(b), "--threads", str(args.threads)] + (["--proposed"] if proposed else [])
            done = subprocess.run(cmd, capture_output=True, text=True)
            if done.returncode != 0:
                raise RuntimeError(f"memory child failed:\n{done.stderr[-3000:]}")
            row = json.loads(done.stdout.strip().splitlines()[-1])
            rows.append(row)
            print(f"  memory b{b} {'proposed' if proposed else 'current '}: step high-water "
                  f"{row['step_peak_rss_gib']:.2f} GiB, peak {row['peak_rss_gib']:.2f} GiB, "
                  f"before step {row['rss_before_step_gib']:.2f} GiB, step {row['step_s'][0]:.1f} s", flush=True)
    return rows


def run_experiment(args: argparse.Namespace) -> int:
    """Current code vs the proposed change, same weights, interleaved; JSON + table."""
    import torch

    from patchalign.speed.inputs import bench_config, make_optimizer, synthetic_batch, train_step
    from patchalign.speed.measure import _fmt, _predict, write_json_atomic
    from patchalign.speed.timing import load_average, time_group
    from patchalign.policy.modeling import PatchAlignPolicy

    torch.set_num_threads(args.threads)
    config = bench_config(args.config)
    current = PatchAlignPolicy(config)
    proposed = PatchAlignPolicy(config)
    proposed.load_state_dict(current.state_dict())
    patched = APPLY[args.experiment](proposed)
    full = config.num_train_timesteps
    one = synthetic_batch(config, 1, seed=1, with_action=False)
    checks: dict[str, Any] = {"patched_modules": patched}

    # Same result: predictions with the same noise, losses with the same per-sample seeds.
    for policy in (current, proposed):
        policy.eval()
    gen = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    t0 = time.perf_counter()
    a = current.predict_action(one, sampler="ddim", num_inference_steps=10, generator=gen())
    b = proposed.predict_action(one, sampler="ddim", num_inference_steps=10, generator=gen())
    checks["first_call_s"] = time.perf_counter() - t0  # includes compilation for 'compile'
    checks["predict_max_abs_diff"] = float((a - b).abs().max())
    train_data = {b_: synthetic_batch(config, b_, seed=b_) for b_ in args.train_batches}
    for policy in (current, proposed):
        policy.train()
    seeded = {**train_data[args.train_batches[0]], "sample_seeds": torch.arange(args.train_batches[0])}
    with torch.no_grad():
        checks["loss_abs_diff"] = float((current.compute_loss(seeded) - proposed.compute_loss(seeded)).abs())
    print("checks:", checks, flush=True)

    rows = []
    if "predict" in args.what:
        for policy in (current, proposed):
            policy.eval()
        fns, params = {}, {}
        for sampler, steps in (("ddpm", full), ("ddim", min(10, full - 1)), ("ddim", min(5, full - 1))):
            for precision in args.precisions:
                for label, policy in (("current", current), ("proposed", proposed)):
                    name = f"predict b1 {sampler}-{steps} {precision} {label}"
                    fns[name] = lambda p=policy, s=sampler, k=steps, pr=precision: _predict(p, one, s, k, pr)
                    params[name] = dict(batch=1, sampler=sampler, steps=steps, precision=precision, variant=label)
        rows += time_group("predict", fns, params, args.repeats, args.warmup)
    if "train" in args.what:
        optimizers = {id(current): make_optimizer(current), id(proposed): make_optimizer(proposed)}
        for policy in (current, proposed):
            policy.train()
        for b_, data in train_data.items():
            fns, params = {}, {}
            for precision in args.precisions:
                for label, policy in (("current", current), ("proposed", proposed)):
                    name = f"train b{b_} {precision} {label}"
                    fns[name] = lambda p=policy, pr=precision, d=data: train_step(p, optimizers[id(p)], d, pr)
                    params[name] = dict(batch=b_, precision=precision, variant=label)
            rows += time_group("train", fns, params, args.repeats, args.warmup)

    memory = run_memory_experiment(args) if "memory" in args.what else []

    lines = ["| variant | current | proposed | speed-up | load |", "|---|---:|---:|---:|---|"]
    for r in rows:
        if r.params["variant"] != "current":
            continue
        twin = next(t for t in rows if t.name == r.name.replace(" current", " proposed"))
        lines.append(f"| {r.name.replace(' current', '')} | {_fmt(r.median_s)} | {_fmt(twin.median_s)} | "
                     f"{r.median_s / twin.median_s:.2f}x | {r.load[0]}->{twin.load[1]} |")
    table = "\n".join(lines)
    print()
    print(table)
    from dataclasses import asdict

    out = Path(args.out)
    write_json_atomic(out, {"experiment": args.experiment, "config": config.to_dict(), "threads": args.threads,
                            "checks": checks, "timings": [asdict(r) for r in rows], "memory": memory, "table": table,
                            "load_end": load_average(), "command": " ".join(sys.argv)})
    print(f"\nwrote {out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if "--experiment-memory-child" in argv:
        return memory_experiment_child(argv)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(parser)
    parser.add_argument("--experiment", choices=EXPERIMENTS,
                        help="measure a proposed policy change against the current code (train/predict only)")
    parser.set_defaults(what=["train", "predict"])
    args = parser.parse_args(argv)
    if args.experiment:
        return run_experiment(args)
    return run_bench(args)


if __name__ == "__main__":
    sys.exit(main())
