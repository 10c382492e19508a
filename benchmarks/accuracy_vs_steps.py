"""Accuracy versus denoising steps: the full DDPM chain against DDIM with fewer steps (issue 7).

One checkpoint, its held-out validation episodes (the trainer's own split:
``patchalign.data.split_episodes`` with the run's ``val_fraction`` and ``split_seed``), and for
every sampler the same samples and the same sampling seeds:

- position error (cm), rotation error (geodesic, deg) and openness accuracy
  (``patchalign.train.trainer.position_rotation_openness_errors``), averaged over samples and
  ``--seeds`` sampling seeds; each fast sampler's difference to the full chain is paired (same
  sample, same seed) and quoted with a 95 % interval;
- ``predict_action`` latency at batch 1 (median of ``--latency-repeats`` interleaved runs).

Writes JSON and a PNG (error vs steps, latency vs steps). Usage::

    .venv/bin/python benchmarks/accuracy_vs_steps.py --checkpoint RUN_OR_CHECKPOINT \\
        [--data STORE] [--val-fraction 0.25] [--steps 5,10,25,50] [--seeds 3] \\
        --out benchmarks/results/accuracy_vs_steps.json --png benchmarks/results/accuracy_vs_steps.png

``--data`` / ``--val-fraction`` default to the values the checkpoint was trained with.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from patchalign.speed.measure import write_json_atomic
from patchalign.speed.timing import load_average, time_interleaved
from patchalign.data import EpisodeDataset, EpisodeStore, collate_samples, split_episodes
from patchalign.policy.modeling import PatchAlignPolicy
from patchalign.train import checkpoint as ckpt
from patchalign.train.config import TrainConfig
from patchalign.train.feature_cache import sampler_config_for
from patchalign.train.trainer import position_rotation_openness_errors

METRICS = ("position_error_cm", "rotation_error_deg", "openness_accuracy")


def checkpoint_folder(path: str | Path) -> Path:
    """A run folder, a training checkpoint or a ``save_pretrained`` folder -> the model folder."""
    return ckpt.policy_folder(path)


def validation_set(folder: Path, data: str | None, val_fraction: float | None,
                   split_seed: int | None) -> tuple[EpisodeDataset, dict[str, Any]]:
    """The checkpoint's validation samples (its trainer's split unless overridden)."""
    meta = ckpt.read_checkpoint_config(folder)
    if "train_config" not in meta and (data is None or val_fraction is None):
        raise ValueError(f"{folder} holds no train_config (not a training checkpoint): pass --data and --val-fraction")
    train = TrainConfig.from_dict(meta["train_config"]) if "train_config" in meta else TrainConfig(model=meta["config"])
    store_path = data or train.data.store
    if not store_path:
        raise ValueError("no store: pass --data STORE")
    frac = train.data.val_fraction if val_fraction is None else val_fraction
    seed = train.data.split_seed if split_seed is None else split_seed
    store = EpisodeStore.open(store_path)
    _, val_ids = split_episodes(store, frac, seed)
    if not val_ids:
        raise ValueError(f"val_fraction {frac} leaves no validation episode in {store_path} ({len(store)} episodes)")
    dataset = EpisodeDataset(store, sampler_config_for(train), val_ids)
    if len(dataset) == 0:
        raise ValueError("the validation split has no samples")
    info = dict(store=str(store_path), val_fraction=frac, split_seed=seed, val_episodes=len(val_ids),
                val_samples=len(dataset), checkpoint_step=meta.get("step"))
    return dataset, info


def _autocast(precision: str):
    if precision == "bf16":
        return torch.autocast(device_type="cpu", dtype=torch.bfloat16)
    return contextlib.nullcontext()


Variant = tuple[str, int, str]
"""(sampler, steps, DDIM timestep spacing: "" = the policy's own schedulers, or "trailing"...)."""


def variant_name(variant: Variant) -> str:
    sampler, steps, spacing = variant
    return f"{sampler}-{steps}" + (f"-{spacing}" if spacing else "")


DDIM_OPTIONS = ("leading", "trailing", "linspace", "clipped")


def _is_eta(option: str) -> bool:
    """``etaX``: DDIM with eta = X (0 deterministic, 1 ancestral sampling)."""
    try:
        return option.startswith("eta") and float(option[3:]) >= 0
    except ValueError:
        return False


@contextlib.contextmanager
def ddim_spacing(policy: PatchAlignPolicy, spacing: str):
    """Temporarily build the policy's DDIM schedulers differently (an experiment, not a setting).

    ``spacing`` joins options with "+": a diffusers ``timestep_spacing`` and/or ``clipped``.
    diffusers' DDIM defaults to "leading" spacing, whose first step is t = T - T/k (90 of 100 at
    k = 10) although sampling starts from pure noise, which belongs to t = T - 1; "trailing"
    starts there (Lin et al. 2024, "Common diffusion noise schedules and sample steps are
    flawed"). ``clipped`` passes ``use_clipped_model_output=True`` to every step: with
    ``clip_sample`` the update then uses the noise implied by the *clipped* x0 estimate instead
    of the raw prediction, so x0 and epsilon stay consistent at high noise. ``etaX`` sets DDIM's
    eta (0 = deterministic, the policy's; 1 = ancestral sampling over the same sub-sequence).
    """
    if not spacing:
        yield
        return
    from diffusers import DDIMScheduler

    options = spacing.split("+")
    timestep_spacing = next((o for o in options if o != "clipped" and not o.startswith("eta")), None)
    eta = next((float(o[3:]) for o in options if o.startswith("eta")), None)
    diffusion = policy.diffusion
    original = diffusion.samplers

    def samplers(kind: str, steps: int):
        if kind != "ddim":
            return original(kind, steps)
        overrides = {"timestep_spacing": timestep_spacing} if timestep_spacing else {}
        pair = tuple(DDIMScheduler.from_config(s.config, **overrides) for s in (diffusion.position, diffusion.rotation))
        for scheduler in pair:
            scheduler.set_timesteps(steps)
            extra = {}
            if "clipped" in options:
                extra["use_clipped_model_output"] = True
            if eta is not None:
                extra["eta"] = eta  # overrides the policy's ddim_eta
            if extra:
                step = scheduler.step
                scheduler.step = lambda *a, _step=step, _extra=extra, **k: _step(*a, **{**k, **_extra})
        return pair

    diffusion.samplers = samplers
    try:
        yield
    finally:
        del diffusion.samplers


def predict(policy: PatchAlignPolicy, inputs: dict[str, Any], variant: Variant, generator: torch.Generator,
            precision: str) -> torch.Tensor:
    sampler, steps, spacing = variant
    with ddim_spacing(policy, spacing), _autocast(precision):
        return policy.predict_action(inputs, sampler=sampler, num_inference_steps=steps, generator=generator)


def evaluate(policy: PatchAlignPolicy, dataset: EpisodeDataset, variants: list[Variant], *, seeds: int,
             batch_size: int, max_samples: int, precision: str) -> dict[str, dict[str, np.ndarray]]:
    """Per-(seed, sample) errors of each sampler: ``{variant: {metric: (seeds, N) array}}``."""
    n = len(dataset) if max_samples <= 0 else min(max_samples, len(dataset))
    picks = np.linspace(0, len(dataset) - 1, num=n).round().astype(int)  # spread over the split
    out = {variant_name(v): {m: np.zeros((seeds, n)) for m in METRICS} for v in variants}
    for start in range(0, n, batch_size):
        rows = picks[start : start + batch_size]
        batch = collate_samples([dataset[int(i)] for i in rows])
        inputs = {k: v for k, v in batch.items() if k not in ("action",)}
        for seed in range(seeds):
            for variant in variants:
                # One generator per (seed, batch): every sampler starts from the same noise.
                gen = torch.Generator().manual_seed(1000 * seed + start)
                pred = predict(policy, inputs, variant, gen, precision)
                errors = position_rotation_openness_errors(pred.float(), batch["action"].float())
                for m in METRICS:
                    out[variant_name(variant)][m][seed, start : start + len(rows)] = errors[m].numpy()
        print(f"  evaluated {min(start + batch_size, n)}/{n} samples", flush=True)
    return out


def summarise(errors: dict[str, dict[str, np.ndarray]], reference: str) -> dict[str, dict[str, float]]:
    """Mean of each metric, and the paired difference to ``reference`` with a 95 % interval
    (per-sample differences averaged over seeds; normal approximation over samples)."""
    out = {}
    for variant, metrics in errors.items():
        row: dict[str, float] = {}
        for m, values in metrics.items():
            row[m] = float(values.mean())
            row[f"{m}_median"] = float(np.median(values))
            per_sample = values.mean(axis=0)
            row[f"{m}_sem"] = float(per_sample.std(ddof=1) / math.sqrt(len(per_sample))) if len(per_sample) > 1 else 0.0
            diff = (values - errors[reference][m]).mean(axis=0)
            half = 1.96 * diff.std(ddof=1) / math.sqrt(len(diff)) if len(diff) > 1 else 0.0
            row[f"{m}_diff"] = float(diff.mean())
            row[f"{m}_diff_ci95"] = float(half)
        out[variant] = row
    return out


def measure_latency(policy: PatchAlignPolicy, dataset: EpisodeDataset, variants: list[Variant], *,
                    repeats: int, precision: str) -> dict[str, dict[str, float]]:
    """Batch-1 ``predict_action`` wall time of each sampler (interleaved, median)."""
    sample = collate_samples([dataset[0]])
    inputs = {k: v for k, v in sample.items() if k != "action"}
    fns = {variant_name(v): (lambda v=v: predict(policy, inputs, v, torch.Generator().manual_seed(0), precision))
           for v in variants}
    stats = time_interleaved(fns, repeats, warmup=1)
    return {name: {"median_s": s["median"], "p25_s": s["p25"], "p75_s": s["p75"], "cpu_median_s": s["cpu_median"]}
            for name, s in stats.items()}


def plot(summary: dict[str, dict[str, float]], latency: dict[str, dict[str, float]], variants: list[Variant],
         path: Path, title: str) -> None:
    """Two panels: errors vs steps (DDIM curve, DDPM full chain as reference), latency vs steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # One curve per few-step sampler and spacing.
    kinds = sorted({(s, sp) for s, _, sp in variants if s != "ddpm"})
    curves = {f"{s.upper() if s == 'ddim' else 'DPM-Solver++'} ({sp or 'policy default'} spacing)":
              sorted((k, variant_name((s, k, sp))) for s2, k, p in variants if s2 == s and p == sp)
              for s, sp in kinds}
    ddpm = [(k, variant_name((s, k, p))) for s, k, p in variants if s == "ddpm"]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    for ax, metric, label in ((axes[0], "position_error_cm", "position error (cm), mean ± 95% CI"),
                              (axes[1], "rotation_error_deg", "rotation error (deg), mean ± 95% CI")):
        for i, (sp, ddim) in enumerate(curves.items()):
            xs = [k for k, _ in ddim]
            ys = [summary[v][metric] for _, v in ddim]
            es = [1.96 * summary[v][f"{metric}_sem"] for _, v in ddim]
            ax.errorbar(xs, ys, yerr=es, marker="o", capsize=3, color=f"C{i}",
                        label=sp)
        for k, v in ddpm:
            ax.axhline(summary[v][metric], color="C3", linestyle="--", label=f"DDPM full chain ({k} steps)")
            ax.errorbar([k], [summary[v][metric]], yerr=[1.96 * summary[v][f"{metric}_sem"]], marker="s",
                        color="C3", capsize=3)
        ax.set_xscale("log")
        ax.set_xlabel("denoising steps")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    ax = axes[2]
    for i, (sp, ddim) in enumerate(curves.items()):
        ax.plot([k for k, _ in ddim], [latency[v]["median_s"] * 1e3 for _, v in ddim], marker="o", color=f"C{i}",
                label=sp)
    for k, v in ddpm:
        ax.plot([k], [latency[v]["median_s"] * 1e3], marker="s", color="C3", linestyle="none",
                label=f"DDPM full chain ({k} steps)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("denoising steps")
    ax.set_ylabel("predict_action latency, batch 1 (ms)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    tmp.replace(path)


def format_table(summary: dict[str, dict[str, float]], latency: dict[str, dict[str, float]], reference: str) -> str:
    lines = ["| sampler | position err cm: mean (Δ vs DDPM ± 95% CI) | median | rotation err deg: mean (Δ ± 95% CI) "
             "| median | openness acc (Δ) | latency b1 s | speed-up |",
             "|---|---|---:|---|---:|---|---:|---:|"]
    base = latency[reference]["median_s"]
    for variant, row in summary.items():
        def cell(m: str, digits: int = 2) -> str:
            if variant == reference:
                return f"{row[m]:.{digits}f}"
            return f"{row[m]:.{digits}f} ({row[m + '_diff']:+.{digits}f} ± {row[m + '_diff_ci95']:.{digits}f})"
        lat = latency[variant]["median_s"]
        lines.append(f"| {variant} | {cell('position_error_cm')} | {row['position_error_cm_median']:.2f} | "
                     f"{cell('rotation_error_deg')} | {row['rotation_error_deg_median']:.2f} | "
                     f"{cell('openness_accuracy', 3)} | {lat:.3f} | {base / lat:.1f}x |")
    return "\n".join(lines)


def _int_list(text: str) -> list[int]:
    values = [int(v) for v in text.split(",") if v.strip()]
    if not values or any(v < 1 for v in values):
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return values


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True, help="run folder, checkpoint folder or save_pretrained folder")
    parser.add_argument("--data", help="episode store (default: the one the checkpoint was trained on)")
    parser.add_argument("--val-fraction", type=float, help="default: the checkpoint's data.val_fraction")
    parser.add_argument("--split-seed", type=int, help="default: the checkpoint's data.split_seed")
    parser.add_argument("--steps", type=_int_list, default=[5, 10, 25, 50], help="DDIM step counts")
    parser.add_argument("--spacings", default="",
                        help="also evaluate DDIM built differently, comma-separated; each a '+'-joined set of "
                             "a diffusers timestep_spacing (leading, trailing, linspace) and/or 'clipped' "
                             "(use_clipped_model_output) and/or etaX (DDIM eta = X), e.g. "
                             "'trailing,clipped,trailing+eta1'. An experiment: "
                             "the policy's own DDIM is always evaluated too")
    parser.add_argument("--samplers", default="ddim", help="few-step samplers: ddim and/or dpmsolver")
    parser.add_argument("--seeds", type=int, default=3, help="sampling seeds per sample")
    parser.add_argument("--max-samples", type=int, default=0, help="validation samples used (0: all)")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--latency-repeats", type=int, default=5)
    parser.add_argument("--precision", choices=("fp32", "bf16"), default="fp32")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/accuracy_vs_steps.json"))
    parser.add_argument("--png", type=Path, help="default: --out with .png")
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error("--seeds must be >= 1")
    torch.set_num_threads(args.threads)

    folder = checkpoint_folder(args.checkpoint)
    policy = PatchAlignPolicy.from_pretrained(folder).eval()
    dataset, info = validation_set(folder, args.data, args.val_fraction, args.split_seed)
    full = policy.config.num_train_timesteps
    steps = sorted({k for k in args.steps if k < full})
    skipped = sorted(set(args.steps) - set(steps))
    if skipped:
        print(f"note: DDIM step counts {skipped} are >= the {full}-step training chain and are skipped")
    spacings = [""] + [sp.strip() for sp in args.spacings.split(",") if sp.strip()]
    bad = [sp for sp in spacings[1:] if any(o not in DDIM_OPTIONS and not _is_eta(o) for o in sp.split("+"))]
    if bad:
        parser.error(f"unknown DDIM option(s) in {bad}; combine {', '.join(DDIM_OPTIONS)} with '+'")
    samplers = [x.strip() for x in args.samplers.split(",") if x.strip()]
    if not samplers or any(x not in ("ddim", "dpmsolver") for x in samplers):
        parser.error(f"--samplers takes ddim and/or dpmsolver, got {args.samplers!r}")
    variants: list[Variant] = [("ddpm", full, "")] + [(x, k, "") for x in samplers for k in steps]
    variants += [("ddim", k, sp) for sp in spacings[1:] for k in steps]
    reference = f"ddpm-{full}"
    print(f"checkpoint {folder} (step {info['checkpoint_step']}), {info['val_samples']} validation samples "
          f"from {info['val_episodes']} episodes; samplers {[variant_name(v) for v in variants]}", flush=True)

    load0 = load_average()
    t0 = time.perf_counter()
    errors = evaluate(policy, dataset, variants, seeds=args.seeds, batch_size=args.batch_size,
                      max_samples=args.max_samples, precision=args.precision)
    summary = summarise(errors, reference)
    eval_s = time.perf_counter() - t0
    load1 = load_average()
    latency = measure_latency(policy, dataset, variants, repeats=args.latency_repeats, precision=args.precision)
    load2 = load_average()

    table = format_table(summary, latency, reference)
    print()
    print(table)
    png = args.png or args.out.with_suffix(".png")
    title = (f"{folder} ({info['val_samples']} val samples x {args.seeds} seeds, {args.precision}, "
             f"{torch.get_num_threads()} threads, load {load0}-{load2})")
    plot(summary, latency, variants, png, title)
    payload = {
        "checkpoint": str(folder), "policy_config": policy.config.to_dict(), **info,
        "seeds": args.seeds, "max_samples": args.max_samples, "precision": args.precision,
        "threads": torch.get_num_threads(), "reference": reference, "summary": summary, "latency": latency,
        "per_sample": {v: {m: a.tolist() for m, a in ms.items()} for v, ms in errors.items()},
        "load": {"eval_start": load0, "eval_end": load1, "latency_end": load2}, "eval_s": eval_s,
        "table": table, "png": str(png), "command": " ".join(sys.argv),
    }
    write_json_atomic(args.out, payload)
    print(f"\nwrote {args.out} and {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
