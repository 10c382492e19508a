"""The exact speed changes of PatchAlign's training step, each switched off and on, in one process.

The changes, all exact (tests: tests/test_fusion.py, tests/test_policy.py, tests/test_encoders.py):

- ``region_subset``: the ``patchalign`` fusion reads the feature of the region nearest to each
  patch and nothing else, so it encodes those regions alone, packed flat over the batch
  (``RegionEncoder.encode(..., needed)``);
- ``drop_invalid``: the action expert drops the scene tokens without geometry that no sample of
  the batch needs (``patchalign.policy.expert.drop_invalid``);
- ``occupied windows`` (``--fusion patch_grid``): the patch-grid ablation encodes only the
  pixel windows with a valid member (an empty window's feature is zero anyway;
  ``MiniPointNet.forward_selected``), against all of them.

This times a full training step (forward, backward, Adam) with neither, each, and both,
interleaved, on real Meta-World frames from a store (or synthetic scenes), and reports how many
of the K regions and of the S tokens were kept.

    python benchmarks/exact_changes.py --preset metaworld_cpu --store STORE --batch 16 \
        --repeats 10 --threads 1 --out benchmarks/results/speed-metaworld-exact-changes/exact_changes_mw.json
    python benchmarks/exact_changes.py --preset metaworld_cpu --fusion patch_grid --store STORE --batch 16 \
        --precision fp32 --repeats 6 --threads 1 --out benchmarks/results/speed-metaworld-exact-changes/exact_changes_mw_patch_grid.json
    python benchmarks/exact_changes.py --preset rlbench_single_view --batch 8 --threads 2 \
        --out benchmarks/results/exact_changes_rlbench.json
"""

from __future__ import annotations

import argparse
import platform

import torch

from patchalign.speed.inputs import make_optimizer, store_batch, synthetic_batch, train_step
from patchalign.speed.timing import cpu_info, time_interleaved
from patchalign.encoders.regions import MiniPointNet, RegionEncoder
from patchalign.policy.modeling import PatchAlignPolicy
from patchalign.atomic import write_json_atomic


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="metaworld_cpu")
    parser.add_argument("--fusion", choices=("patchalign", "patch_grid"), default="patchalign")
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
    model = config.model.replace(fusion=args.fusion)
    torch.manual_seed(0)
    policy = PatchAlignPolicy(model).train()
    optimizer = make_optimizer(policy)
    batch = store_batch(config, args.store, args.batch) if args.store else synthetic_batch(model, args.batch)

    needed_counts: list[int] = []
    kept_tokens: list[tuple[int, int]] = []
    if args.fusion == "patch_grid":
        variants = _window_variants(policy, optimizer, batch, args.precision, needed_counts)
    else:
        variants = _region_variants(policy, optimizer, batch, args.precision, needed_counts, kept_tokens)
    timings = time_interleaved(variants, repeats=args.repeats, warmup=args.warmup)
    base = next(iter(timings.values()))["median"]
    ratios = {name: base / t["median"] for name, t in timings.items()}  # against the first (the full computation)
    cpu = cpu_info()
    result = {
        "preset": args.preset, "store": args.store, "batch": args.batch, "precision": args.precision,
        "fusion": args.fusion, "threads": args.threads, "num_regions": model.num_regions,
        # Regions (or, for patch_grid, windows) encoded per batch, all samples together.
        "encoded_groups_per_batch": ({"median": sorted(needed_counts)[len(needed_counts) // 2],
                                      "min": min(needed_counts), "max": max(needed_counts)} if needed_counts else None),
        "kept_tokens_of": sorted(set(kept_tokens)),
        "timings_s": timings, "speedup_vs_full": ratios,
        "cpu": cpu, "python": platform.python_version(),
        "torch": torch.__version__,
    }
    for name, t in timings.items():
        print(f"{name:20s} median {t['median']:.3f} s (p25 {t['p25']:.3f}, p75 {t['p75']:.3f}), {ratios[name]:.2f}x")
    print(f"groups encoded per batch {result['encoded_groups_per_batch']} (of K = {model.num_regions} regions or "
          f"{(model.image_size // model.patch_stride) ** 2} windows per sample); tokens kept (of S) "
          f"{result['kept_tokens_of']}; {cpu}")
    if args.out:
        write_json_atomic(args.out, result)


def _region_variants(policy, optimizer, batch, precision, needed_counts, kept_tokens):
    """The patchalign fusion: region subset and token dropping, each off and on."""
    import patchalign.policy.expert as expert

    subset_encode, real_drop = RegionEncoder.encode, expert.drop_invalid

    def counting_encode(self, points, centers, groups, needed=None):
        if needed is not None:
            needed_counts.append(int(needed.sum()))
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
                train_step(policy, optimizer, batch, precision)
            finally:
                RegionEncoder.encode, expert.drop_invalid = subset_encode, real_drop
        return run

    return {"neither": step_with(False, False), "region subset": step_with(True, False),
            "drop invalid tokens": step_with(False, True), "both": step_with(True, True)}


def _window_variants(policy, optimizer, batch, precision, needed_counts):
    """The patch_grid fusion: every pixel window through the PointNet, or the occupied ones."""
    selected_forward = MiniPointNet.forward_selected

    def every_window(self, selected, offsets_of, mask_of=None):
        b, g = selected.shape
        sample, window = torch.arange(b).repeat_interleave(g), torch.arange(g).repeat(b)
        offsets = offsets_of(sample, window)
        return self(offsets.view(b, g, *offsets.shape[1:]), None if mask_of is None else mask_of(sample, window).view(b, g, -1))

    def counting(self, selected, offsets_of, mask_of=None):
        needed_counts.append(int(selected.sum()))
        return selected_forward(self, selected, offsets_of, mask_of)

    def step_with(forward):
        def run():
            MiniPointNet.forward_selected = forward
            try:
                train_step(policy, optimizer, batch, precision)
            finally:
                MiniPointNet.forward_selected = selected_forward
        return run

    return {"all windows": step_with(every_window), "occupied windows": step_with(counting)}


if __name__ == "__main__":
    main()
