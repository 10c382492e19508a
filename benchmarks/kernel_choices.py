"""Kernel choices of the policy on CPU, forward + backward at the shapes of a batch-8 step.

Two choices the policy makes by dtype/autograd, each timed against its alternatives (medians
of interleaved repeats), so the reasons in the code stay checkable:

- ``attention``: SDPA's fused CPU kernel vs its math backend vs three plain ops
  (``patchalign.policy.attention.attend`` takes the plain ops for bf16 on CPU), at the four
  attention shapes of the RLBench configuration (8 heads, head width 18);
- ``member-max``: the PointNet's max over group members on one checkpoint chunk
  (8, 128, 32, 128): ``max(dim)`` with indices vs ``amax`` vs the policy's ``masked_max``;
- ``backbone``: the frozen RN50 (no grad) under bf16 autocast as CLIP's modules (every
  weight cast per call, BatchNorms as separate passes) vs the policy's BatchNorm-folded bf16
  copy, at batch 1 and 8, 256².

    .venv/bin/python benchmarks/kernel_choices.py --threads 2 --out benchmarks/results/kernels.json
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from torch.nn.attention import SDPBackend, sdpa_kernel

from patchalign.atomic import write_json_atomic
from patchalign.speed.timing import time_interleaved
from patchalign.encoders.regions import masked_max
from patchalign.policy.attention import attend

# (queries, keys) of the policy's attention calls in a training step at batch 8.
ATTENTION_SHAPES = {"scene->language": (1024, 53), "history->scene": (3, 1024), "trajectory->scene": (1, 1024),
                    "self [trajectory; context]": (206, 206)}
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}


def interleaved(fns: dict, repeats: int) -> dict[str, float]:
    """Median ms of each function, run round-robin after one warm-up run each."""
    return {name: s["median"] * 1e3 for name, s in time_interleaved(fns, repeats, warmup=1).items()}


def attention_rows(repeats: int) -> list[dict]:
    rows = []
    scale = 1 / math.sqrt(18)
    for label, dtype in DTYPES.items():
        for shape_name, (nq, nk) in ATTENTION_SHAPES.items():
            g = torch.Generator().manual_seed(0)
            q0, k0 = (torch.randn(8, 8, n, 18, generator=g).to(dtype) for n in (nq, nk))
            v0 = torch.randn(8, 8, nk, 15, generator=g).to(dtype)
            mask = torch.rand(8, 1, 1, nk, generator=g) > 0.1

            def run(kind: str):
                def step():
                    q, k, v = (t.detach().requires_grad_(True) for t in (q0, k0, v0))
                    if kind == "policy (attend)":
                        out = attend(q, k, v, mask, scale=scale)
                    else:
                        backend = SDPBackend.FLASH_ATTENTION if kind == "SDPA fused" else SDPBackend.MATH
                        with sdpa_kernel(backend):
                            out = F.scaled_dot_product_attention(q, k, F.pad(v, (0, 3)), attn_mask=mask,
                                                                 scale=scale)[..., :15]
                    out.float().sum().backward()
                return step

            kinds = ("SDPA fused", "SDPA math", "policy (attend)")
            times = interleaved({kind: run(kind) for kind in kinds}, repeats)
            rows.append({"kernel": "attention", "dtype": label, "shape": shape_name, "ms": times})
    return rows


def member_max_rows(repeats: int) -> list[dict]:
    rows = []
    for label, dtype in DTYPES.items():
        x0 = torch.randn(8, 128, 32, 128, generator=torch.Generator().manual_seed(0)).to(dtype)
        grad = torch.randn(8, 128, 128, generator=torch.Generator().manual_seed(1)).to(dtype)
        reducers = {"max(dim) with indices": lambda t: t.max(dim=-2).values,
                    "amax": lambda t: t.amax(dim=-2),
                    "policy (masked_max)": lambda t: masked_max(t, None, dim=-2)}

        def run(reduce):
            def step():
                x = x0.detach().requires_grad_(True)
                reduce(x).backward(grad)
            return step

        def checkpointed(reduce):
            # What a training step does per chunk: a forward whose activations are dropped
            # (with autograd on), the recomputation, then the backward.
            def step():
                reduce(x0.detach().requires_grad_(True))
                run(reduce)()
            return step

        forward = interleaved({name: (lambda r=r: r(x0)) for name, r in reducers.items()}, repeats)
        both = interleaved({name: run(r) for name, r in reducers.items()}, repeats)
        twice = interleaved({name: checkpointed(r) for name, r in reducers.items()}, repeats)
        rows.append({"kernel": "member max", "dtype": label, "shape": "forward (no grad)", "ms": forward})
        rows.append({"kernel": "member max", "dtype": label, "shape": "forward + backward", "ms": both})
        rows.append({"kernel": "member max", "dtype": label, "shape": "checkpointed: 2 forwards + backward",
                     "ms": twice})
    return rows


def backbone_rows(repeats: int) -> list[dict]:
    from patchalign.encoders.clip_weights import load_clip
    from patchalign.encoders.vision import FrozenCLIPResNet

    backbone = FrozenCLIPResNet(load_clip("random", seed=0).visual, ["layer2", "layer3", "layer4"])
    rows = []
    for batch in (1, 8):
        rgb = torch.rand(batch, 3, 256, 256, generator=torch.Generator().manual_seed(batch))

        def modules():
            x = ((rgb - backbone.mean) / backbone.std).contiguous(memory_format=torch.channels_last)
            with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
                return backbone._run(backbone.stem, backbone.layers, x)

        def policy():
            with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
                return backbone(rgb)

        times = interleaved({"CLIP modules under autocast": modules, "policy (folded bf16 copy)": policy}, repeats)
        rows.append({"kernel": "frozen RN50 bf16", "dtype": "bf16", "shape": f"batch {batch}, 256x256", "ms": times})
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--what", default="attention,member-max,backbone")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=9)
    parser.add_argument("--out", default="benchmarks/results/kernel_choices.json")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    what = [w for w in args.what.split(",") if w]
    unknown = set(what) - {"attention", "member-max", "backbone"}
    if unknown:
        parser.error(f"unknown --what {sorted(unknown)}")
    rows = (attention_rows(args.repeats) if "attention" in what else []) + \
        (member_max_rows(args.repeats) if "member-max" in what else []) + \
        (backbone_rows(args.repeats) if "backbone" in what else [])
    lines = []
    for r in rows:
        cells = ", ".join(f"{k} {v:.2f} ms" for k, v in r["ms"].items())
        lines.append(f"| {r['kernel']} | {r['dtype']} | {r['shape']} | {cells} |")
    table = "\n".join(["| kernel | dtype | shape (attention: forward + backward) | medians |", "|---|---|---|---|", *lines])
    print(table)
    write_json_atomic(Path(args.out), {"rows": rows, "threads": args.threads, "repeats": args.repeats,
                                       "table": table, "finished": time.strftime("%Y-%m-%d %H:%M:%S"),
                                       "command": " ".join(["benchmarks/kernel_choices.py", *(argv or sys.argv[1:])])})
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
