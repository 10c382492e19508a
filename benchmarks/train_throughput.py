"""Training samples per second of ``patchalign train`` itself, two source trees alternating.

What a user gets from a training run: each tree trains its own preset on the same store for
``--steps`` steps (data loading, caches, forward, backward, clipping, Adam, EMA: everything
``Trainer.train_step`` does), and the per-step times it logs (``train/step_time_s``, every step)
after ``--warmup`` steps give its samples per second. The base revision runs from a temporary
git worktree, the working tree from ``src/``; fresh processes, the trees alternating, the order
swapped every round, so load from other users falls on both alike::

    .venv/bin/python benchmarks/train_throughput.py --base 3141bd7 --store runs/store_mw5 --rounds 3 \\
        --base-set 'data.cameras=["corner2_dp3"]' --out benchmarks/results/speed-metaworld-train-throughput/006c637_vs_3141bd7.json

Both trees get the same ``--set`` overrides (logging every step, no validation or checkpoint
inside the timed steps, and the precision the new tree's ``auto`` resolves to on this machine,
since an old tree may not know ``auto``); ``--base-set`` / ``--new-set`` go to one tree only
(a camera the base's preset names differently, a cache the new tree should use).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ab_revisions import REPO, checked_out, git  # the sibling script: one way to check a revision out

from patchalign.atomic import write_json_atomic
from patchalign.precision import resolve_precision
from patchalign.speed.timing import cpu_info, load_average


def train_once(src: Path, preset: str, store: str, steps: int, overrides: list[str], run_dir: Path,
               threads: int) -> dict:
    """One ``patchalign train`` process of the tree at ``src``; its logged step times."""
    if run_dir.exists():
        shutil.rmtree(run_dir)
    env = {**os.environ, "PYTHONPATH": str(src), "OMP_NUM_THREADS": str(threads)}
    cmd = [sys.executable, "-m", "patchalign", "train", "--preset", preset, "--data", store, "--out", str(run_dir),
           "--max-steps", str(steps)]
    for item in overrides:
        cmd += ["--set", item]
    started = time.perf_counter()
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - started
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed (PYTHONPATH={src}):\n{done.stderr[-3000:]}")
    times = {}
    for line in (run_dir / "metrics.jsonl").read_text().splitlines():
        row = json.loads(line)
        if "train/step_time_s" in row:
            times[int(row["step"])] = float(row["train/step_time_s"])
    if len(times) < steps:
        raise RuntimeError(f"{run_dir}/metrics.jsonl logged {len(times)} of {steps} steps (is log_every=1 honoured?)")
    optim = json.loads((run_dir / "train_config.json").read_text())["optim"]
    return {"step_times_s": [times[s] for s in sorted(times)], "wall_s": wall,
            "samples_per_step": int(optim["batch_size"]) * int(optim.get("grad_accumulation", 1))}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--base", required=True, help="git revision of the base tree")
    parser.add_argument("--store", required=True, help="the episode store both trees train on")
    parser.add_argument("--preset", default="metaworld_cpu", help="each tree's own preset of this name")
    parser.add_argument("--fusions", default="patchalign,baseline")
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=5, help="first steps left out of the median")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--precision", default="auto", help="given to both trees; auto: what it resolves to here")
    parser.add_argument("--set", dest="both", action="append", default=[], help="FIELD=VALUE for both trees")
    parser.add_argument("--base-set", action="append", default=[], help="FIELD=VALUE for the base tree only")
    parser.add_argument("--new-set", action="append", default=[], help="FIELD=VALUE for the working tree only")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    if args.steps <= args.warmup:
        parser.error("--steps must exceed --warmup")
    if args.rounds < 1:
        parser.error("--rounds must be >= 1")
    precision = resolve_precision(args.precision, "cpu")
    common = ["log_every=1", "val_every=1000000", "checkpoint_every=1000000", "progress=false",
              f"precision={json.dumps(precision)}", *args.both]
    base_rev = git("rev-parse", args.base)
    store = str(Path(args.store).resolve())
    results: dict[str, dict] = {}
    with tempfile.TemporaryDirectory(prefix="patchalign-throughput-") as tmp:
        tmp = Path(tmp)
        with checked_out(base_rev, tmp / "base") as worktree:
            trees = {"base": (worktree / "src", args.base_set), "new": (REPO / "src", args.new_set)}
            for fusion in [f for f in args.fusions.split(",") if f]:
                rounds = []
                for i in range(args.rounds):
                    order = ("base", "new") if i % 2 == 0 else ("new", "base")
                    result = {"load_start": load_average()}
                    for name in order:
                        src, own = trees[name]
                        overrides = [f"model.fusion={json.dumps(fusion)}", *common, *own]
                        result[name] = train_once(src, args.preset, store, args.steps, overrides, tmp / f"run_{name}",
                                                  args.threads)
                        kept = result[name]["step_times_s"][args.warmup:]
                        result[name]["median_step_s"] = statistics.median(kept)
                        print(f"{fusion} round {i + 1} {name}: median step {result[name]['median_step_s']:.3f} s "
                              f"(process {result[name]['wall_s']:.0f} s)", flush=True)
                    result["load_end"] = load_average()
                    rounds.append(result)
                # Samples per second, new over base (the step ratio when both batches are equal).
                ratios = [(r["new"]["samples_per_step"] / r["new"]["median_step_s"])
                          / (r["base"]["samples_per_step"] / r["base"]["median_step_s"]) for r in rounds]
                base_s = statistics.median(r["base"]["median_step_s"] for r in rounds)
                new_s = statistics.median(r["new"]["median_step_s"] for r in rounds)
                batch = {name: rounds[0][name]["samples_per_step"] for name in trees}
                results[fusion] = {"rounds": rounds, "base_step_s": base_s, "new_step_s": new_s,
                                   "base_samples_per_s": batch["base"] / base_s, "new_samples_per_s": batch["new"] / new_s,
                                   "speedup_median": statistics.median(ratios), "speedup_range": [min(ratios), max(ratios)]}
    lines = ["| fusion | base step (s) | new step (s) | samples/s base → new | new/base samples/s (median, range over rounds) |",
             "|---|---:|---:|---|---|"]
    for fusion, r in results.items():
        lo, hi = r["speedup_range"]
        lines.append(f"| {fusion} | {r['base_step_s']:.3f} | {r['new_step_s']:.3f} | "
                     f"{r['base_samples_per_s']:.1f} → {r['new_samples_per_s']:.1f} | "
                     f"{r['speedup_median']:.2f}× ({lo:.2f}–{hi:.2f}) |")
    table = "\n".join(lines)
    print()
    print(table)
    payload = {"base": base_rev, "new": git("rev-parse", "HEAD"), "new_diff": git("diff", "--stat", "HEAD"),
               "preset": args.preset, "store": store, "steps": args.steps, "warmup": args.warmup,
               "threads": args.threads, "precision": precision, "common_overrides": common,
               "base_overrides": args.base_set, "new_overrides": args.new_set,
               "cpu": cpu_info(), "results": results, "table": table, "finished": time.strftime("%Y-%m-%d %H:%M:%S"),
               "command": " ".join([sys.argv[0], *(sys.argv[1:] if argv is None else argv)])}
    write_json_atomic(args.out, payload)
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
