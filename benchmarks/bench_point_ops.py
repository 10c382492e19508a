"""CPU timing of the point operations of the geometric branch (FPS and kNN).

Cases (method.md §2b: N' = 4096 points, K = N'/4 or fewer centers, M = 32):

* ``regions``   - 8 clouds of 4096 points -> 256 FPS centers, k = 32 kNN of the centers.
* ``policy``    - 1 cloud of 4096 points -> 1024 centers, k = 32.
* ``policy_b8`` - 8 clouds of 4096 points -> 1024 centers, k = 32.

For each case it times the library baselines and our functions, reports the
median of ``--repeats`` runs after warm-up (plus the spread), checks that the
variants agree, prints a table and writes JSON (atomically) to ``--out``.

Usage::

    .venv/bin/python benchmarks/bench_point_ops.py --out benchmarks/results/speed-point-ops/point_ops.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from patchalign.geometry import farthest_point_sample, fpsample_available, gather, k_nearest, kdtree_available

CASES = {
    "regions": dict(batch=8, points=4096, centers=256, k=32),
    "policy": dict(batch=1, points=4096, centers=1024, k=32),
    "policy_b8": dict(batch=8, points=4096, centers=1024, k=32),
}


@dataclass
class Timing:
    case: str
    op: str
    variant: str
    median_ms: float
    p25_ms: float
    p75_ms: float
    repeats: int
    note: str = ""


def time_interleaved(
    fns: dict[str, Callable[[], object]], repeats: int, warmup: int
) -> dict[str, tuple[float, float, float]]:
    """(median, 25th, 75th percentile) wall time in ms of each function.

    The variants run round-robin (one call of each per round, the order
    rotating every round) so that load from other users of a shared CPU
    falls on all of them alike instead of on whichever ran during a burst.
    """
    names = list(fns)
    for _ in range(warmup):
        for name in names:
            fns[name]()
    samples: dict[str, list[float]] = {name: [] for name in names}
    for r in range(repeats):
        for name in names[r % len(names):] + names[: r % len(names)]:
            start = time.perf_counter()
            fns[name]()
            samples[name].append((time.perf_counter() - start) * 1e3)
    out = {}
    for name, values in samples.items():
        q25, _, q75 = statistics.quantiles(values, n=4)
        out[name] = (statistics.median(values), q25, q75)
    return out


def textbook_torch_fps(xyz: torch.Tensor, k: int) -> torch.Tensor:
    """The usual few-line torch FPS (fresh tensors each step), as a reference point."""
    batch, n, _ = xyz.shape
    idx = torch.zeros(batch, k, dtype=torch.long)
    nearest = torch.full((batch, n), float("inf"))
    current = torch.zeros(batch, dtype=torch.long)
    rows = torch.arange(batch)
    for i in range(k):
        idx[:, i] = current
        nearest = torch.minimum(nearest, ((xyz - xyz[rows, current].unsqueeze(1)) ** 2).sum(-1))
        current = nearest.argmax(-1)
    return idx


def fpsample_per_cloud(xyz: torch.Tensor, k: int, exact: bool) -> torch.Tensor:
    import fpsample

    clouds = xyz.numpy()
    if exact:
        rows = [fpsample.fps_sampling(c, k, start_idx=0) for c in clouds]
    else:
        rows = [fpsample.bucket_fps_kdline_sampling(c, k, h=7, start_idx=0) for c in clouds]
    return torch.from_numpy(np.stack(rows).astype(np.int64))


def cdist_topk(query: torch.Tensor, points: torch.Tensor, k: int) -> torch.Tensor:
    return torch.cdist(query, points).topk(k, dim=-1, largest=False).indices


def ckdtree_per_cloud(query: torch.Tensor, points: torch.Tensor, k: int) -> torch.Tensor:
    from scipy.spatial import cKDTree

    workers = torch.get_num_threads()
    rows = [cKDTree(p).query(q, k=k, workers=workers)[1] for q, p in zip(query.numpy(), points.numpy())]
    return torch.from_numpy(np.stack(rows).astype(np.int64))


def coverage_radius(xyz: torch.Tensor, idx: torch.Tensor) -> float:
    """Largest distance from a point to its nearest center (the FPS objective)."""
    return float(torch.cdist(xyz.double(), gather(xyz.double(), idx)).amin(-1).amax())


def _fps_from(cloud: torch.Tensor, start: int, k: int) -> torch.Tensor:
    """Exact FPS of one (N, 3) cloud from a given start index (reference, float32)."""
    picks = [start]
    nearest = ((cloud - cloud[start]) ** 2).sum(-1)
    for _ in range(k - 1):
        nxt = int(nearest.argmax())
        picks.append(nxt)
        nearest = torch.minimum(nearest, ((cloud - cloud[nxt]) ** 2).sum(-1))
    return torch.tensor(picks)


def bench_case(name: str, spec: dict, repeats: int, warmup: int, seed: int) -> tuple[list[Timing], dict]:
    gen = torch.Generator().manual_seed(seed)
    xyz = torch.rand(spec["batch"], spec["points"], 3, generator=gen)
    centers, k = spec["centers"], spec["k"]
    timings: list[Timing] = []
    checks: dict = {}

    def record(op: str, fns: dict[str, Callable[[], object]], notes: dict[str, str]) -> None:
        for variant, (med, q25, q75) in time_interleaved(fns, repeats, warmup).items():
            timings.append(Timing(name, op, variant, med, q25, q75, repeats, notes.get(variant, "")))
            print(f"  {name:10s} {op:4s} {variant:34s} {med:9.2f} ms  [{q25:.2f}, {q75:.2f}]", flush=True)

    # ---- FPS
    fps: dict[str, Callable[[], object]] = {
        "torch textbook loop": lambda: textbook_torch_fps(xyz, centers),
        "ours backend=torch": lambda: farthest_point_sample(xyz, centers, backend="torch"),
    }
    notes = {}
    ours_torch = farthest_point_sample(xyz, centers, backend="torch")
    if fpsample_available():
        fps["fpsample.fps_sampling (exact)"] = lambda: fpsample_per_cloud(xyz, centers, True)
        fps["fpsample.bucket_fps_kdline h=7"] = lambda: fpsample_per_cloud(xyz, centers, False)
        notes["fpsample.bucket_fps_kdline h=7"] = "exact FPS, but not from start_idx"
        exact = fpsample_per_cloud(xyz, centers, exact=True)
        bucket = fpsample_per_cloud(xyz, centers, exact=False)
        checks["fps_exact_equals_torch"] = bool(torch.equal(exact, ours_torch))
        checks["fps_bucket_starts_at_start_idx"] = bool((bucket[:, 0] == 0).all())
        checks["fps_bucket_exact_from_its_own_start"] = all(
            torch.equal(_fps_from(xyz[b], int(bucket[b, 0]), centers), bucket[b]) for b in range(xyz.shape[0])
        )
        checks["coverage_radius_exact"] = coverage_radius(xyz, exact)
        checks["coverage_radius_bucket"] = coverage_radius(xyz, bucket)
    fps["ours backend=auto"] = lambda: farthest_point_sample(xyz, centers)
    auto = farthest_point_sample(xyz, centers)
    checks["fps_auto_equals_torch"] = bool(torch.equal(auto, ours_torch))
    record("fps", fps, notes)

    # ---- kNN of the centers
    query = gather(xyz, auto)
    knn: dict[str, Callable[[], object]] = {
        "torch cdist+topk": lambda: cdist_topk(query, xyz, k),
        "ours backend=torch": lambda: k_nearest(query, xyz, k, backend="torch"),
    }
    if kdtree_available():
        knn["scipy cKDTree per cloud"] = lambda: ckdtree_per_cloud(query, xyz, k)
    knn["ours backend=auto"] = lambda: k_nearest(query, xyz, k)
    reference = cdist_topk(query, xyz, k)
    for backend in ("torch", "auto"):
        got = k_nearest(query, xyz, k, backend=backend)
        checks[f"knn_{backend}_index_agreement_with_cdist"] = float((got == reference).float().mean())
    record("knn", knn, {})
    return timings, checks


def write_json_atomic(path: Path, payload: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        json.dump(payload, fh, indent=2)
    os.replace(tmp, path)


def print_table(timings: list[Timing]) -> None:
    print("\n| case | op | variant | median ms | p25-p75 ms | vs fastest library |")
    print("|---|---|---|---:|---:|---:|")
    libraries = {"fpsample.fps_sampling (exact)", "fpsample.bucket_fps_kdline h=7", "torch cdist+topk",
                 "scipy cKDTree per cloud"}
    for t in timings:
        lib = [u.median_ms for u in timings if u.case == t.case and u.op == t.op and u.variant in libraries]
        ratio = f"{t.median_ms / min(lib):.2f}x" if lib else "-"
        print(f"| {t.case} | {t.op} | {t.variant} | {t.median_ms:.2f} | {t.p25_ms:.2f}-{t.p75_ms:.2f} | {ratio} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/point_ops.json"))
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.repeats < 15:
        parser.error("--repeats must be >= 15 (medians of fewer runs are too noisy on a shared CPU)")
    torch.set_num_threads(args.threads)

    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {platform.processor() or platform.machine()}")
    timings: list[Timing] = []
    checks: dict = {}
    for name in args.cases:
        case_timings, case_checks = bench_case(name, CASES[name], args.repeats, args.warmup, args.seed)
        timings += case_timings
        checks[name] = case_checks
    print_table(timings)
    print("\nchecks:", json.dumps(checks, indent=2))
    write_json_atomic(
        args.out,
        {
            "torch": torch.__version__,
            "threads": torch.get_num_threads(),
            "cases": {name: CASES[name] for name in args.cases},
            "repeats": args.repeats,
            "warmup": args.warmup,
            "timings": [asdict(t) for t in timings],
            "checks": checks,
        },
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
