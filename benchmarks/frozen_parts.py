"""What precomputing the frozen parts saves in a training step, measured in one process.

Three paths of one training step (forward, backward, Adam) on the same real frames of a store,
interleaved (round-robin, the order rotating):

- ``live``: the CLIP backbone and the point subset / FPS / kNN computed in the step;
- ``features cached``: the backbone's output read from the frozen-feature cache
  (``feature_cache``);
- ``features + regions cached``: also the subset, FPS centres and kNN groups read from the region
  cache (``region_cache``; variants without a region branch skip this path).

Every path uses the same draws of the point subset (the region cache's), so all three compute
the same loss up to the backbone's float rounding.

    python benchmarks/frozen_parts.py --preset metaworld_cpu --store runs/store_mw5 --fusions patchalign,baseline \\
        --batch 16 --repeats 10 --threads 1 --out benchmarks/results/speed-metaworld-exact-changes/frozen_parts_mw.json
"""

from __future__ import annotations

import argparse
import json

import torch

from patchalign.atomic import write_json_atomic
from patchalign.data import EpisodeStore
from patchalign.policy.modeling import PatchAlignPolicy
from patchalign.speed.inputs import make_optimizer, store_batch, train_step
from patchalign.speed.timing import cpu_info, load_average, time_interleaved
from patchalign.train.config import apply_overrides, load_preset
from patchalign.train.feature_cache import FeatureCache, sampler_config_for
from patchalign.train.region_cache import RegionCache, draw_seed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="metaworld_cpu")
    parser.add_argument("--store", required=True)
    parser.add_argument("--fusions", default="patchalign,baseline")
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--precision", choices=("fp32", "bf16"), default="bf16")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--cache-dir", help="the caches' root (default: beside the store, where training puts them)")
    parser.add_argument("--out")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    config = apply_overrides(load_preset(args.preset), [f"data.store={json.dumps(args.store)}"])
    store = EpisodeStore.open(args.store)
    sampler = sampler_config_for(config)
    batch = store_batch(config, args.store, args.batch)
    draws = [i % 4 for i in range(args.batch)]
    batch["subset_seeds"] = torch.tensor([draw_seed(int(e), int(f), d) for e, f, d in
                                          zip(batch["episode"], batch["frame"], draws)])
    sub = (lambda name: f"{args.cache_dir}/{name}") if args.cache_dir else (lambda name: None)
    features = FeatureCache.for_training(store, sampler, config.model, folder=sub("features"), progress=False)
    cached_features = features.lookup(batch["episode"], batch["frame"])
    results = {}
    for fusion in [f for f in args.fusions.split(",") if f]:
        model = config.model.replace(fusion=fusion)
        torch.manual_seed(0)
        policy = PatchAlignPolicy(model).train()
        optimizer = make_optimizer(policy)
        paths = {"live": batch, "features cached": {**batch, "backbone_features": cached_features}}
        if model.uses_regions:
            regions = RegionCache.for_training(store, sampler, model, draws=4, folder=sub("regions"))
            paths["features + regions cached"] = {**paths["features cached"],
                                                  **regions.lookup(batch["episode"], batch["frame"], draws)}
        fns = {name: (lambda b=b: train_step(policy, optimizer, b, args.precision)) for name, b in paths.items()}
        load_start = load_average()
        timings = time_interleaved(fns, repeats=args.repeats, warmup=args.warmup)
        base = timings["live"]["median"]
        results[fusion] = {"timings_s": timings, "speedup_vs_live": {n: base / t["median"] for n, t in timings.items()},
                           "load": [load_start, load_average()]}
        for name, t in timings.items():
            print(f"{fusion:12s} {name:28s} median {t['median']:.3f} s (p25 {t['p25']:.3f}, p75 {t['p75']:.3f}), "
                  f"{base / t['median']:.2f}x vs live")
    payload = {"preset": args.preset, "store": args.store, "batch": args.batch, "precision": args.precision,
               "threads": args.threads, "cpu": cpu_info(), "torch": torch.__version__, "results": results}
    print(json.dumps(payload["cpu"]))
    if args.out:
        write_json_atomic(args.out, payload)


if __name__ == "__main__":
    main()
