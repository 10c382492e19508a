"""Held-out errors of several checkpoints on the same samples, paired against a reference.

Success rates at small budgets are mostly zeros (a Meta-World episode needs every pose of a
long trajectory right); the sampled-pose error on held-out demonstrations separates policies
much earlier. Every checkpoint sees the same validation samples (the reference run's split)
and the same initial noise, so differences are paired (95 % interval over samples)::

    .venv/bin/python benchmarks/heldout_errors.py --reference patchalign=runs/ablation/patchalign/seed0 \\
        baseline=runs/ablation/baseline/seed0 ... --out results/metaworld-medium5-measured-target-table3/heldout_errors.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from accuracy_vs_steps import METRICS, checkpoint_folder, evaluate, summarise, validation_set  # noqa: E402

from patchalign.policy.modeling import PatchAlignPolicy  # noqa: E402


def _named(text: str) -> tuple[str, str]:
    name, sep, path = text.partition("=")
    if not sep or not name or not path:
        raise argparse.ArgumentTypeError(f"expected NAME=RUN, got {text!r}")
    return name, path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reference", type=_named, required=True, help="NAME=RUN the others are compared with")
    parser.add_argument("runs", type=_named, nargs="+", help="NAME=RUN (run folder or checkpoint)")
    parser.add_argument("--sampler", default=None, help="override the checkpoints' sampler (ddpm, ddim, dpmsolver)")
    parser.add_argument("--steps", type=int, default=0, help="inference steps (0: each checkpoint's own)")
    parser.add_argument("--ddim-eta", type=float, help="override the checkpoints' model.ddim_eta")
    parser.add_argument("--timestep-spacing", help="override the checkpoints' model.timestep_spacing")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--max-samples", type=int, default=64)
    parser.add_argument("--precision", choices=("fp32", "bf16"), default="bf16")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    runs = [args.reference, *args.runs]
    dataset, info = validation_set(checkpoint_folder(runs[0][1]), None, None, None)
    errors: dict[str, dict[str, np.ndarray]] = {}
    for name, path in runs:
        folder = checkpoint_folder(path)
        # Sampling settings only: the same for every checkpoint, so the comparison is fair.
        overrides = {k: v for k, v in (("ddim_eta", args.ddim_eta), ("timestep_spacing", args.timestep_spacing))
                     if v is not None}
        policy = PatchAlignPolicy.from_pretrained(folder, **overrides).eval()
        sampler = args.sampler or policy.config.sampler
        steps = args.steps or policy.config.inference_steps
        variant = (sampler, steps, "")
        result = evaluate(policy, dataset, [variant], seeds=args.seeds, batch_size=16,
                          max_samples=args.max_samples, precision=args.precision)
        errors[name] = next(iter(result.values()))
        print(f"{name}: {folder} ({sampler}-{steps}, eta {policy.config.ddim_eta}, "
              f"{policy.config.timestep_spacing} spacing)", flush=True)
    summary = summarise(errors, runs[0][0])
    lines = [f"| policy | position err cm (Δ vs {runs[0][0]} ± 95 % CI) | rotation err deg (Δ ± CI) | "
             "openness acc (Δ ± CI) |", "|---|---|---|---|"]
    for name, row in summary.items():
        cells = []
        for m, digits in zip(METRICS, (2, 2, 3)):
            cell = f"{row[m]:.{digits}f}"
            if name != runs[0][0]:
                cell += f" ({row[m + '_diff']:+.{digits}f} ± {row[m + '_diff_ci95']:.{digits}f})"
            cells.append(cell)
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    table = "\n".join(lines)
    print(table)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    payload = {"runs": dict(runs), "reference": runs[0][0], **info, "seeds": args.seeds,
               "max_samples": args.max_samples, "precision": args.precision, "summary": summary,
               "table": table, "command": " ".join(sys.argv)}
    tmp = args.out.with_suffix(".tmp")
    tmp.write_text(json.dumps(payload, indent=2))
    tmp.replace(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
