"""A/B of two source trees of patchalign: ``patchalign bench`` run alternately in fresh processes.

For changes already made to the policy (``bench_policy.py --experiment`` measures proposed
ones on one process): the base revision is checked out into a temporary git worktree and
``python -m patchalign bench ARGS`` runs ``--rounds`` times per tree, alternating base and
working tree (each process imports its own tree's ``src/`` through ``PYTHONPATH``). A row's
figure is the median over rounds of each process's median, and the ratio base / new is
computed per round, so a noisy spell hurts both sides of the same round::

    .venv/bin/python benchmarks/ab_revisions.py --base HEAD --rounds 3 -- \\
        --config rlbench --what train --train-batches 8 --repeats 3 --threads 2

Everything after ``--`` goes to ``patchalign bench`` (without ``--out``). Writes JSON
(``--out``) with both trees' revisions, the working tree's diff summary and every round.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

from patchalign.atomic import write_json_atomic

REPO = Path(__file__).resolve().parents[1]


def git(*args: str, cwd: Path = REPO) -> str:
    return subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True, text=True).stdout.strip()


@contextlib.contextmanager
def checked_out(rev: str, folder: Path) -> Iterator[Path]:
    """``rev`` checked out into a detached git worktree at ``folder``, removed afterwards."""
    git("worktree", "add", "--detach", str(folder), rev)
    try:
        yield folder
    finally:
        git("worktree", "remove", "--force", str(folder))


def run_tree(src: Path, bench_args: list[str], out: Path) -> dict:
    env = {**os.environ, "PYTHONPATH": str(src)}
    cmd = [sys.executable, "-m", "patchalign", "bench", *bench_args, "--out", str(out)]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed (PYTHONPATH={src}):\n{done.stderr[-3000:]}")
    payload = json.loads(out.read_text())
    imported = payload["meta"].get("source", {})
    return {"timings": {t["name"]: t["median_s"] for t in payload["timings"]},
            "memory": {f"b{m['batch']}": m.get("peak_rss_gib") for m in payload.get("memory", [])},
            "load": [payload["meta"]["load_start"], payload["meta"]["load_end"]], "source": imported}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if "--" in argv:
        cut = argv.index("--")
        own, bench_args = argv[:cut], argv[cut + 1:]
    else:
        own, bench_args = argv, []
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", default="HEAD", help="git revision of the base tree (default HEAD)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "ab_revisions.json"))
    args = parser.parse_args(own)
    if "--out" in bench_args:
        parser.error("give --out before '--' (it names this script's JSON)")
    if args.rounds < 1:
        parser.error("--rounds must be >= 1")
    base_rev = git("rev-parse", args.base)
    with tempfile.TemporaryDirectory(prefix="patchalign-ab-") as tmp:
        tmp = Path(tmp)
        with checked_out(base_rev, tmp / "base") as worktree:
            trees = {"base": worktree / "src", "new": REPO / "src"}
            rounds = []
            for i in range(args.rounds):
                order = ("base", "new") if i % 2 == 0 else ("new", "base")
                result = {}
                for name in order:
                    result[name] = run_tree(trees[name], bench_args, tmp / f"{name}_{i}.json")
                    print(f"round {i + 1} {name}: " + ", ".join(
                        f"{k} {v * 1e3:.0f} ms" for k, v in result[name]["timings"].items()), flush=True)
                rounds.append(result)
    rows = []
    for name in rounds[0]["base"]["timings"]:
        base = [r["base"]["timings"][name] for r in rounds]
        new = [r["new"]["timings"][name] for r in rounds]
        ratios = [b / n for b, n in zip(base, new)]
        rows.append({"name": name, "base_s": statistics.median(base), "new_s": statistics.median(new),
                     "speedup_median": statistics.median(ratios), "speedup_range": [min(ratios), max(ratios)]})
    lines = ["| row | base | new | base/new (median, range over rounds) |", "|---|---:|---:|---|"]
    for r in rows:
        lo, hi = r["speedup_range"]
        lines.append(f"| {r['name']} | {r['base_s'] * 1e3:.0f} ms | {r['new_s'] * 1e3:.0f} ms | "
                     f"{r['speedup_median']:.2f}x ({lo:.2f}-{hi:.2f}) |")
    table = "\n".join(lines)
    print()
    print(table)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    payload = {"base": base_rev, "new": git("rev-parse", "HEAD"), "new_diff": git("diff", "--stat", "HEAD"),
               "bench_args": bench_args, "rounds": rounds, "rows": rows, "table": table,
               "finished": time.strftime("%Y-%m-%d %H:%M:%S"), "command": " ".join([sys.argv[0], *argv])}
    write_json_atomic(out, payload)
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
