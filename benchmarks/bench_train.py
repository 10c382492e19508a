"""CPU cost of one training step of the preset policies, and where it goes.

For each configuration (a preset's model, a batch size, fp32 or bf16 autocast, live or cached
CLIP features) a fresh subprocess builds the policy with random CLIP weights, runs ``--warmup``
training steps (forward = ``compute_losses``, backward, Adam step, exactly as the trainer does
with per-sample seeds) and then ``--repeats`` timed ones, and reports medians of:

* ``step``: the whole optimiser step (s), and samples/s = batch / step;
* ``backbone``: the frozen CLIP ResNet-50 (``policy.vision.backbone``; 0 with cached features);
* ``regions``: the region encoder (``policy.fusion.regions``: point subset, FPS, kNN, PointNet);
* ``language``: the language encoder (``policy.language``; instructions are cached after the
  first call, so ~0);
* ``transformer``: the rest of the forward (pyramid, fusion, the action expert, the losses);
* ``backward_optimizer``: backward pass + Adam step + zero_grad;

and the process's peak resident memory (``ru_maxrss``, which needs the fresh process: a peak
never goes down). Cached features are precomputed once with the backbone and passed as
``batch["backbone_features"]`` (what ``feature_cache`` does in training).

Batches are synthetic but in the canonical layout (docs/contracts.md): random RGB, a point cloud
spread over the preset's workspace box with 10% invalid (NaN) pixels, poses inside the box.

Usage::

    .venv/bin/python benchmarks/bench_train.py --out benchmarks/results/speed-train-step-presets/train.json
    .venv/bin/python benchmarks/bench_train.py --only rlbench_b8_fp32_live --repeats 3

The numbers are only as quiet as the machine: the load average is recorded with them.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Iterator

PRESET_ALIASES = {"metaworld": "metaworld_cpu", "rlbench": "rlbench_single_view"}


@dataclass(frozen=True)
class Case:
    """One measured configuration."""

    preset: str
    batch: int
    precision: str  # fp32 | bf16
    features: str  # live | cached

    @property
    def name(self) -> str:
        short = {v: k for k, v in PRESET_ALIASES.items()}[self.preset]
        return f"{short}_b{self.batch}_{self.precision}_{self.features}"


def default_cases() -> list[Case]:
    cases = []
    for precision in ("fp32", "bf16"):
        for features in ("live", "cached"):
            cases.append(Case("metaworld_cpu", 16, precision, features))
    for precision in ("fp32", "bf16"):
        for features in ("live", "cached"):
            cases.append(Case("rlbench_single_view", 8, precision, features))
    for precision in ("fp32", "bf16"):
        cases.append(Case("rlbench_single_view", 16, precision, "live"))
    return cases


# --- the worker (one configuration, one fresh process) ----------------------------------------
class PhaseTimer:
    """Accumulates wall time of wrapped module forwards per phase name."""

    def __init__(self) -> None:
        self.totals: dict[str, float] = {}

    @contextmanager
    def phase(self, name: str) -> Iterator[None]:
        tic = time.perf_counter()
        try:
            yield
        finally:
            self.totals[name] = self.totals.get(name, 0.0) + time.perf_counter() - tic

    def wrap(self, module, name: str) -> None:
        """Time every call of ``module`` (an instance-level forward wrapper)."""
        forward = module.forward

        def timed(*args, **kwargs):
            with self.phase(name):
                return forward(*args, **kwargs)

        module.forward = timed

    def reset(self) -> None:
        self.totals = {}


def synthetic_batch(model_config, batch: int, seed: int = 0) -> dict[str, Any]:
    """A canonical batch ``(B, ncam, 3, S, S)`` whose points fill the workspace box."""
    import torch

    g = torch.Generator().manual_seed(seed)
    s, ncam = model_config.image_size, model_config.num_cameras
    lo, hi = torch.tensor(model_config.workspace_lower), torch.tensor(model_config.workspace_upper)
    # Keep points 5% inside the box so none is invalid by accident.
    inner_lo, inner_hi = lo + 0.05 * (hi - lo), hi - 0.05 * (hi - lo)
    pcd = inner_lo.view(1, 1, 3, 1, 1) + torch.rand(batch, ncam, 3, s, s, generator=g) * (
        inner_hi - inner_lo).view(1, 1, 3, 1, 1)
    holes = torch.rand(batch, ncam, 1, s, s, generator=g) < 0.1
    pcd = pcd.masked_fill(holes, float("nan"))

    def poses(n: int) -> torch.Tensor:
        xyz = inner_lo + torch.rand(batch, n, 3, generator=g) * (inner_hi - inner_lo)
        quat = torch.nn.functional.normalize(torch.randn(batch, n, 4, generator=g), dim=-1)
        return torch.cat([xyz, quat, (torch.rand(batch, n, 1, generator=g) > 0.5).float()], dim=-1)

    words = ["red", "green", "blue", "yellow"]
    return {
        "rgb": torch.rand(batch, ncam, 3, s, s, generator=g),
        "pcd": pcd,
        "gripper_history": poses(model_config.num_history),
        "action": poses(model_config.horizon),
        "instruction": [f"put the {words[i % 4]} block in the drawer" for i in range(batch)],
    }


def run_case(case: Case, repeats: int, warmup: int, threads: int, profile: bool = False) -> dict[str, Any]:
    import contextlib

    import torch

    from patchalign.policy.modeling import PatchAlignPolicy
    from patchalign.train.config import apply_overrides, load_preset
    from patchalign.train.trainer import sample_seed

    torch.set_num_threads(threads)
    config = apply_overrides(load_preset(case.preset), ["model.backbone_weights=random"]).model
    policy = PatchAlignPolicy(config).train()
    optimizer = torch.optim.Adam(policy.trainable_parameters(), lr=1e-4)
    batch = synthetic_batch(config, case.batch)
    if case.features == "cached":
        with torch.no_grad():
            feats = policy.vision.backbone(batch["rgb"].flatten(0, 1))
        batch["backbone_features"] = {k: v.unflatten(0, (case.batch, config.num_cameras)).float().contiguous()
                                      for k, v in feats.items()}
    rss_built = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    timer = PhaseTimer()
    timer.wrap(policy.vision.backbone, "backbone")
    if getattr(policy.fusion, "regions", None) is not None:
        timer.wrap(policy.fusion.regions, "regions")
    timer.wrap(policy.language, "language")
    autocast = (torch.autocast("cpu", dtype=torch.bfloat16) if case.precision == "bf16"
                else contextlib.nullcontext())
    rows = []
    for step in range(warmup + repeats):
        batch["sample_seeds"] = torch.tensor([sample_seed(0, step, i) for i in range(case.batch)])
        timer.reset()
        tic = time.perf_counter()
        with autocast:
            loss = policy.compute_losses(batch)["loss"]
        forward = time.perf_counter() - tic
        tic2 = time.perf_counter()
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        backward = time.perf_counter() - tic2
        if not torch.isfinite(loss.detach()):
            raise FloatingPointError(f"{case.name}: non-finite loss at step {step}")
        if step >= warmup:
            parts = {k: timer.totals.get(k, 0.0) for k in ("backbone", "regions", "language")}
            parts["transformer"] = forward - sum(parts.values())
            rows.append({"step": forward + backward, "forward": forward, "backward_optimizer": backward, **parts})
    top_ops = profile_step(policy, optimizer, batch, autocast) if profile else None
    median = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
    spread = {k: (min(r[k] for r in rows), max(r[k] for r in rows)) for k in ("step",)}
    return {
        "case": asdict(case), "name": case.name, "threads": threads, "repeats": repeats, "warmup": warmup,
        "median_s": median, "step_min_max_s": spread["step"], "samples_per_s": case.batch / median["step"],
        "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2,
        "rss_after_build_gib": rss_built / 1024,
        "trainable_parameters": sum(p.numel() for p in policy.trainable_parameters()),
        "top_ops": top_ops,
        "model": {k: getattr(config, k) for k in ("image_size", "embedding_dim", "num_points", "num_train_timesteps",
                                                  "language_encoder", "fusion")},
    }


def profile_step(policy, optimizer, batch, autocast, top: int = 15) -> list[dict[str, Any]]:
    """One more step under ``torch.profiler``: the ``top`` operators by self CPU time."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        with autocast:
            loss = policy.compute_losses(batch)["loss"]
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
    events = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)[:top]
    return [{"op": e.key, "self_s": e.self_cpu_time_total / 1e6, "calls": e.count} for e in events]


# --- the driver ---------------------------------------------------------------------------------
def load_average() -> tuple[float, float, float]:
    return os.getloadavg()


def measure(case: Case, args: argparse.Namespace) -> dict[str, Any]:
    """Run one case in a fresh interpreter (for an honest peak RSS) and return its JSON."""
    cmd = [sys.executable, __file__, "--worker", json.dumps(asdict(case)), "--repeats", str(args.repeats),
           "--warmup", str(args.warmup), "--threads", str(args.threads)] + (["--profile"] if args.profile else [])
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    load_before = load_average()
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=args.timeout)
    if done.returncode != 0:
        raise RuntimeError(f"{case.name} failed:\n{done.stderr[-3000:]}")
    result = json.loads(done.stdout.strip().splitlines()[-1])
    result["load_average_before"] = load_before
    result["load_average_after"] = load_average()
    return result


def table(results: list[dict[str, Any]]) -> str:
    head = ("| case | step s (min–max) | samples/s | backbone | regions | transformer | bwd+opt | "
            "peak RSS GiB | load 1 min |")
    lines = [head, "|" + "---|" * 9]
    for r in results:
        m = r["median_s"]
        lo, hi = r["step_min_max_s"]
        lines.append(
            f"| {r['name']} | {m['step']:.2f} ({lo:.2f}–{hi:.2f}) | {r['samples_per_s']:.1f} | {m['backbone']:.2f} | "
            f"{m['regions']:.2f} | {m['transformer']:.2f} | {m['backward_optimizer']:.2f} | "
            f"{r['peak_rss_gib']:.2f} | {r['load_average_before'][0]:.1f}→{r['load_average_after'][0]:.1f} |"
        )
    return "\n".join(lines)


def write_json_atomic(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    with os.fdopen(fd, "w") as handle:
        json.dump(obj, handle, indent=2)
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=5, help="timed steps per case (median reported)")
    parser.add_argument("--warmup", type=int, default=2, help="untimed steps first")
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    parser.add_argument("--only", nargs="*", help="case names to run (default: all)")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "train.json")
    parser.add_argument("--timeout", type=float, default=1800, help="seconds per case")
    parser.add_argument("--profile", action="store_true",
                        help="also profile one step per case (torch.profiler, top operators by self CPU time)")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        result = run_case(Case(**json.loads(args.worker)), args.repeats, args.warmup, args.threads, args.profile)
        print(json.dumps(result))
        return 0

    import torch

    cases = default_cases()
    if args.only:
        unknown = sorted(set(args.only) - {c.name for c in cases})
        if unknown:
            raise SystemExit(f"unknown case(s) {unknown}; cases: {', '.join(c.name for c in cases)}")
        cases = [c for c in cases if c.name in args.only]
    results = []
    for case in cases:
        print(f"{case.name} ...", file=sys.stderr, flush=True)
        results.append(measure(case, args))
        print(table(results[-1:]).splitlines()[-1], file=sys.stderr, flush=True)
    report = {
        "torch": torch.__version__, "python": platform.python_version(), "machine": platform.machine(),
        "cpus": os.cpu_count(), "threads": args.threads, "repeats": args.repeats, "warmup": args.warmup,
        "command": " ".join([Path(sys.executable).name, *sys.argv]), "results": results,
    }
    if args.out.exists() and args.only:  # a partial rerun updates the cases it ran
        previous = json.loads(args.out.read_text())
        kept = [r for r in previous.get("results", []) if r["name"] not in {c.name for c in cases}]
        report["results"] = kept + results
    write_json_atomic(args.out, report)
    print(table(results))
    for r in results:
        if r.get("top_ops"):
            print(f"\n{r['name']}: top operators of one profiled step (self CPU s, calls)")
            for op in r["top_ops"]:
                print(f"  {op['self_s']:7.3f}  {op['calls']:6d}  {op['op']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
