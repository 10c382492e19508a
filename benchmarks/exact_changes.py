"""The exact speed changes of PatchAlign's training step, each switched off and on, in one process.

Two changes, both exact (tests: tests/test_fusion.py, tests/test_policy.py):

- ``region_subset``: the ``patchalign`` fusion reads the feature of the region nearest to each
  patch and nothing else, so it encodes those regions alone (``RegionEncoder.encode(...,
  needed)``);
- ``drop_invalid``: the action expert drops the scene tokens without geometry that no sample of
  the batch needs (``patchalign.policy.expert.drop_invalid``).

This times a full training step (forward, backward, Adam) with neither, each, and both,
interleaved, on real Meta-World frames from a store (or synthetic scenes), and reports how many
of the K regions and of the S tokens were kept.

    python benchmarks/exact_changes.py --preset metaworld_cpu --store STORE --batch 16 \
        --repeats 10 --threads 1 --out benchmarks/results/exact_changes_mw.json
    python benchmarks/exact_changes.py --preset rlbench_single_view --batch 8 --threads 2 \
        --out benchmarks/results/exact_changes_rlbench.json
"""

from __future__ import annotations

import argparse
import platform
import subprocess

import torch

from patchalign.speed.inputs import make_optimizer, store_batch, synthetic_batch, train_step
from patchalign.speed.timing import time_interleaved
from patchalign.encoders.regions import RegionEncoder
from patchalign.policy.modeling import PatchAlignPolicy
from patchalign.atomic import write_json_atomic


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="metaworld_cpu")
    parser.add_argument("--store", help="episode store to take the batch from (default: synthetic scenes)")
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--precision", choices=("fp32", "bf16"), default="bf16")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    from patchalign.train.config import apply_overrides, load_preset

    config = load_preset(args.preset)
    if args.store:
        config = apply_overrides(config, [f'data.store="{args.store}"'])
    model = config.model
    torch.manual_seed(0)
    policy = PatchAlignPolicy(model).train()
    optimizer = make_optimizer(policy)
    batch = store_batch(config, args.store, args.batch) if args.store else synthetic_batch(model, args.batch)

    import patchalign.policy.expert as expert

    subset_encode, real_drop = RegionEncoder.encode, expert.drop_invalid
    needed_counts: list[int] = []
    kept_tokens: list[tuple[int, int]] = []

    def counting_encode(self, points, centers, groups, needed=None):
        if needed is not None:
            needed_counts.append(int(needed.sum(dim=1).max()))
        return subset_encode(self, points, centers, groups, needed)

    def full_encode(self, points, centers, groups, needed=None):
        return subset_encode(self, points, centers, groups, None)

    def counting_drop(scene):
        out = real_drop(scene)
        kept_tokens.append((int(out.tokens.shape[1]), int(scene.tokens.shape[1])))
        return out

    def step_with(subset: bool, drop: bool):
        def run():
            RegionEncoder.encode = counting_encode if subset else full_encode
            expert.drop_invalid = counting_drop if drop else (lambda scene: scene)
            try:
                train_step(policy, optimizer, batch, args.precision)
            finally:
                RegionEncoder.encode, expert.drop_invalid = subset_encode, real_drop
        return run

    variants = {"neither": step_with(False, False), "region subset": step_with(True, False),
                "drop invalid tokens": step_with(False, True), "both": step_with(True, True)}
    timings = time_interleaved(variants, repeats=args.repeats, warmup=args.warmup)
    base = timings["neither"]["median"]
    ratios = {name: base / t["median"] for name, t in timings.items()}
    lscpu = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
    cpu = next((line.split(":", 1)[1].strip() for line in lscpu.splitlines() if line.startswith("Model name")), "")
    flags = next((line.split(":", 1)[1].split() for line in lscpu.splitlines() if line.startswith("Flags")), [])
    result = {
        "preset": args.preset, "store": args.store, "batch": args.batch, "precision": args.precision,
        "threads": args.threads, "num_regions": model.num_regions,
        "needed_regions_max_per_batch": ({"median": sorted(needed_counts)[len(needed_counts) // 2],
                                          "min": min(needed_counts), "max": max(needed_counts)} if needed_counts else None),
        "kept_tokens_of": sorted(set(kept_tokens)),
        "timings_s": timings, "speedup_vs_neither": ratios,
        "cpu": cpu, "amx": any(f.startswith("amx") for f in flags), "python": platform.python_version(),
        "torch": torch.__version__,
    }
    for name, t in timings.items():
        print(f"{name:20s} median {t['median']:.3f} s (p25 {t['p25']:.3f}, p75 {t['p75']:.3f}), {ratios[name]:.2f}x")
    print(f"needed regions per batch (max over samples) {result['needed_regions_max_per_batch']} of K = "
          f"{model.num_regions}; tokens kept (of S) {result['kept_tokens_of']}; {cpu}, AMX {result['amx']}")
    if args.out:
        write_json_atomic(args.out, result)


if __name__ == "__main__":
    main()
