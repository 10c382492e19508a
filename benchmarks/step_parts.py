"""Where one training step of ``patchalign train`` goes: its parts timed one after the other.

A :class:`~patchalign.train.trainer.Trainer` at a preset on a real store runs what
``Trainer.train_step`` runs, with a timer around each part: reading and collating the batch
(``load``), seeds and cache lookups (``prepare``), the forward pass, the backward pass, gradient
clipping, the optimiser step and the EMA update. The scene-geometry part of the forward pass
(``scene_geometry`` + ``patch_positions``) and, for variants with regions, the parameter-free
grouping (point subset, FPS, kNN) are timed again on their own without autograd, as shares of the
forward pass. Medians over ``--steps`` steps after ``--warmup``::

    python benchmarks/step_parts.py --store runs/store_mw5 --fusion patchalign --threads 1 \\
        --out benchmarks/results/speed-metaworld-train-throughput/step_parts_patchalign.json

The parts add up to the step (``sum_of_parts_s`` against ``step_s``: a full ``train_step`` timed
between them), which is how the figures of docs/experiments/speed-metaworld-train-throughput.md
(4484200) were read.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import tempfile
import time

import torch

from patchalign.atomic import write_json_atomic
from patchalign.fusion import region_cloud
from patchalign.policy.modeling import _sample_generators
from patchalign.speed.timing import cpu_info, load_average
from patchalign.train.config import apply_overrides, load_preset
from patchalign.train.trainer import Trainer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--store", required=True)
    parser.add_argument("--preset", default="metaworld_cpu")
    parser.add_argument("--fusion", default="patchalign")
    parser.add_argument("--steps", type=int, default=15)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--set", dest="overrides", action="append", default=[], help="FIELD=VALUE for the preset")
    parser.add_argument("--out")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    config = apply_overrides(load_preset(args.preset), [f'model.fusion="{args.fusion}"', f'data.store="{args.store}"',
                                                        "progress=false", *args.overrides])
    trainer = Trainer(config, tempfile.mkdtemp(prefix="step-parts-"))
    policy, model = trainer.policy, trainer.model
    batches = trainer._batches()
    for _ in range(args.warmup):
        trainer.train_step(batches)
    times: dict[str, list[float]] = {}
    load_start = load_average()

    def timed(name: str, fn):
        start = time.perf_counter()
        out = fn()
        times.setdefault(name, []).append(time.perf_counter() - start)
        return out

    for _ in range(args.steps):
        timed("step_s", lambda: trainer.train_step(batches))
        raw = timed("load", lambda: next(batches))
        batch = timed("prepare", lambda: trainer._prepare(raw, trainer.step, 0, train=True))
        model.train()
        with torch.no_grad():
            geometry = timed("forward: scene geometry (no autograd)", lambda: policy.scene_geometry(batch))
            timed("forward: patch positions (no autograd)", lambda: policy.patch_positions(geometry[0], geometry[1]))
            if policy.config.uses_regions and "region_keep" not in batch:
                points, valid = region_cloud(geometry[0], geometry[1] if geometry[2] is None else geometry[2])
                generators = _sample_generators(batch, points.device, key="sample_seeds")
                timed("forward: subset + FPS + kNN (no autograd)",
                      lambda: policy.fusion.regions.group_indices(points, valid, generators))
        with trainer._autocast():
            terms = timed("forward", lambda: model(batch))
            timed("backward", lambda: terms["loss"].backward())
        timed("clip", lambda: torch.nn.utils.clip_grad_norm_(policy.trainable_parameters(), config.optim.grad_clip))
        timed("optimizer", lambda: (trainer.optimizer.step(), trainer.optimizer.zero_grad(set_to_none=True)))
        timed("ema", trainer._update_ema)
    medians = {name: statistics.median(values) for name, values in times.items()}
    whole = ("load", "prepare", "forward", "backward", "clip", "optimizer", "ema")
    result = {
        "preset": args.preset, "fusion": args.fusion, "threads": args.threads, "steps": args.steps,
        "precision": str(trainer.precision), "overrides": args.overrides, "medians_s": medians,
        "sum_of_parts_s": sum(medians[name] for name in whole), "load_average": [load_start, load_average()],
        "cpu": cpu_info(), "torch": torch.__version__, "python": platform.python_version(),
    }
    width = max(map(len, medians))
    for name, value in medians.items():
        print(f"{name:<{width}}  {value * 1e3:8.1f} ms")
    print(f"{'sum of parts':<{width}}  {result['sum_of_parts_s'] * 1e3:8.1f} ms")
    if args.out:
        write_json_atomic(args.out, result, indent=2)


if __name__ == "__main__":
    main()
