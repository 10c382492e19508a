"""What a training step costs under several recipes, measured side by side in one process.

Each ``--recipe NAME=FIELD=VALUE[;FIELD=VALUE...]`` builds its own
:class:`~patchalign.train.trainer.Trainer` on the store (the preset with those overrides; the
first recipe is the reference), and the recipes take turns: ``--rounds`` rounds of ``--steps``
``train_step`` calls each, the order rotating every round, so load from other work falls on all
alike. Reported per recipe: the median step (over every timed step), samples per second, and the
ratio of the reference's median step to its own (> 1: faster), with the spread over rounds::

    python benchmarks/recipe_step_costs.py --store runs/store_mw5 --threads 1 --rounds 4 --steps 8 \\
        --recipe 'today=' --recipe 'np512=model.num_points=512' \\
        --recipe 'b8=optim.batch_size=8' --out benchmarks/results/speed-metaworld-recipes/step_costs.json

The fusion is the preset's unless a recipe sets ``model.fusion``. Time per step is not time to a
working policy: a recipe that changes what a step learns is judged by closed-loop success
(``benchmarks/time_to_success.py``); this says what its steps cost.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time

import torch

from patchalign.atomic import write_json_atomic
from patchalign.speed.timing import cpu_info, load_average
from patchalign.train.config import apply_overrides, load_preset
from patchalign.train.trainer import Trainer


def parse_recipe(text: str) -> tuple[str, list[str]]:
    """``"np512=model.num_points=512;optim.lr=1e-3"`` -> ``("np512", ["model.num_points=512", "optim.lr=1e-3"])``."""
    name, _, rest = text.partition("=")
    if not name:
        raise argparse.ArgumentTypeError(f"a recipe is NAME=FIELD=VALUE[;FIELD=VALUE...], got {text!r}")
    return name, [item for item in rest.split(";") if item]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--store", required=True)
    p.add_argument("--preset", default="metaworld_cpu")
    p.add_argument("--recipe", action="append", type=parse_recipe, required=True,
                   help="NAME=FIELD=VALUE[;FIELD=VALUE...] (repeat; the first is the reference)")
    p.add_argument("--rounds", type=int, default=4)
    p.add_argument("--steps", type=int, default=8, help="timed steps per recipe and round")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    names = [name for name, _ in args.recipe]
    if len(set(names)) != len(names):
        p.error(f"recipe names must differ, got {names}")
    trainers, batches, configs = {}, {}, {}
    for name, overrides in args.recipe:
        config = apply_overrides(load_preset(args.preset), [f"data.store={json.dumps(args.store)}", "progress=false",
                                                            *overrides])
        trainer = Trainer(config, tempfile.mkdtemp(prefix=f"recipe-{name}-"))
        trainers[name], batches[name], configs[name] = trainer, trainer._batches(), config
        for _ in range(args.warmup):
            trainer.train_step(batches[name])
    times: dict[str, list[list[float]]] = {name: [] for name in names}
    loads = [load_average()]
    for round_ in range(args.rounds):
        order = names[round_ % len(names):] + names[:round_ % len(names)]
        for name in order:
            steps = []
            for _ in range(args.steps):
                tic = time.perf_counter()
                trainers[name].train_step(batches[name])
                steps.append(time.perf_counter() - tic)
            times[name].append(steps)
        loads.append(load_average())
    reference = names[0]
    ref_median = statistics.median(t for r in times[reference] for t in r)
    rows = []
    for name in names:
        flat = [t for r in times[name] for t in r]
        per_round = [statistics.median(times[reference][i]) / statistics.median(r) for i, r in enumerate(times[name])]
        median = statistics.median(flat)
        rows.append({"recipe": name, "overrides": dict(args.recipe)[name], "fusion": configs[name].model.fusion,
                     "batch": configs[name].optim.batch_size, "precision": str(trainers[name].precision),
                     "median_step_s": median, "samples_per_s": configs[name].optim.batch_size / median,
                     "speedup_vs_reference": ref_median / median, "speedup_range_over_rounds": [min(per_round),
                                                                                              max(per_round)]})
    payload = {"command": [sys.argv[0], *(argv if argv is not None else sys.argv[1:])], "preset": args.preset,
               "store": args.store, "threads": args.threads, "rounds": args.rounds, "steps": args.steps,
               "machine": cpu_info(), "torch": torch.__version__, "load_average": loads, "recipes": rows,
               "step_times_s": times}
    print("| recipe | fusion | batch | precision | median step (s) | samples/s | vs reference (range) |")
    print("|---|---|---:|---|---:|---:|---|")
    for r in rows:
        lo, hi = r["speedup_range_over_rounds"]
        print(f"| {r['recipe']} | {r['fusion']} | {r['batch']} | {r['precision']} | {r['median_step_s']:.3f} | "
              f"{r['samples_per_s']:.1f} | {r['speedup_vs_reference']:.2f}x ({lo:.2f}-{hi:.2f}) |")
    print(f"load {loads}")
    if args.out:
        write_json_atomic(args.out, payload, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
