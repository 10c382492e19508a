"""The figures of RESULTS.md, drawn from the evaluation and curve JSONs under results/.

Usage (from the repository root; needs matplotlib):

    python results/figures/make_figures.py [--out results/figures]

Writes learning_curves.png (closed-loop success and held-out position error against the
training step, PatchAlign and the 3DDA baseline, training seed 0, beside the closed-loop
ceiling and the trivial predictors), table3.png (Table III at 6000 steps: the mean over the two
training seeds as bars, each seed as a point, the 1000-step means beside them, and the paper's
RLBench means in their order) and table3_per_task.png, and prints the success figures of the
results page as computed here, so that each can be checked against its JSON. No number is typed
into this file: the paper's means are read from `patchalign.apps.ablate`.
"""

import argparse
import ast
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "results"
CEILING = RESULTS / "metaworld-ceiling-commanded-vs-measured" / "ceiling_commanded" / "results.json"
DEMO3 = ["reach-v3", "button-press-topdown-v3", "drawer-close-v3"]
MEDIUM5 = ["coffee-pull-v3", "coffee-push-v3", "push-wall-v3", "soccer-v3", "sweep-into-v3"]
VARIANTS = ["baseline", "patch_grid", "global_token", "global_injection", "patchalign"]
COLOURS = {"patchalign": "tab:blue", "baseline": "tab:orange", "patch_grid": "tab:green",
           "global_token": "tab:purple", "global_injection": "tab:red"}

# The experiments on the results page: (label, folder, run name pattern with {v} and {s}, seeds).
FINALS = [
    ("demo's three, 10 demos, 6000 steps", "metaworld-demo3-10demos-6000steps", "final_mw3L_{v}_s{s}", [0, 1]),
    ("demo's three, 40 demos, 6000 steps", "metaworld-demo3-40demos-6000steps", "final_mw3d40L_{v}_s{s}", [0, 1]),
    ("demo's three, 100 reach + 40 + 40 demos, 6000 steps", "metaworld-demo3-reach100demos-6000steps",
     "final_mw3r100_{v}_s{s}", [0, 1, 2]),
    ("five medium, 10 demos, 6000 steps", "metaworld-medium5-6000steps", "final_mw5L_{v}_s{s}", [0, 1]),
]


def load(path: Path) -> dict:
    return json.loads(path.read_text())


def ablate_constants() -> tuple[dict, dict]:
    """PAPER_RLBENCH_MEANS and VARIANT_ROWS from the ablate app, read without importing it."""
    tree = ast.parse((ROOT / "src" / "patchalign" / "apps" / "ablate.py").read_text())
    found = {}
    for node in tree.body:
        if isinstance(node, ast.Assign) and isinstance(node.targets[0], ast.Name):
            if node.targets[0].id in ("PAPER_RLBENCH_MEANS", "VARIANT_ROWS"):
                found[node.targets[0].id] = ast.literal_eval(node.value)
    return found["PAPER_RLBENCH_MEANS"], found["VARIANT_ROWS"]


def ceiling(tasks: list[str]) -> float:
    """The closed-loop ceiling over tasks, in %: the mean of the per-task success rates."""
    per_task = load(CEILING)["tasks"]
    return 100.0 * sum(sum(per_task[t]["successes"]) / len(per_task[t]["successes"]) for t in tasks) / len(tasks)


def first_episodes(report: dict, tasks: list[str], episodes: int, seeds: int = 1) -> float:
    """Success in % over the first `episodes` episodes of the first `seeds` evaluation seeds."""
    ok = n = 0
    for t in tasks:
        for run in report["tasks"][t]["runs"][:seeds]:
            for step in run["success_steps"][:episodes]:
                ok += step is not None
                n += 1
    return 100.0 * ok / n


def mean_std(values: list[float]) -> tuple[float, float]:
    m = sum(values) / len(values)
    return m, (sum((v - m) ** 2 for v in values) / len(values)) ** 0.5


def print_finals() -> None:
    print("| experiment | variant | per training seed | mean ± std over training seeds (ddof 0) |")
    print("|---|---|---|---|")
    for label, folder, pattern, seeds in FINALS:
        for v in ("patchalign", "baseline"):
            per_seed = [100.0 * load(RESULTS / folder / pattern.format(v=v, s=s) / "results.json")["summary"]["mean"]
                        for s in seeds]
            m, sd = mean_std(per_seed)
            print(f"| {label} | {v} | {' / '.join(f'{x:.1f}' for x in per_seed)} | {m:.1f} ± {sd:.1f} |")
    table = load(RESULTS / "metaworld-medium5-table3-6000steps" / "table3_6000.json")
    for name, row in table.items():
        m, sd = mean_std(row["per_seed"])
        print(f"| Table III, 6000 steps, same episodes | {name} | {' / '.join(f'{x:.1f}' for x in row['per_seed'])} "
              f"| {m:.1f} ± {sd:.1f} |")
    for arm in ("off", "auto"):
        r = load(RESULTS / "metaworld-medium5-region-cache" / f"final_mw5L_patchalign_rc{arm}_s0" / "results.json")
        print(f"| five medium, fp32 AVX2-only, region_cache={arm} | patchalign | {100 * r['summary']['mean']:.1f} | one seed |")
    # The ceiling run covers the eleven medium tasks and the demo's three (its --tasks argument).
    medium11 = [t for t in load(CEILING)["tasks"] if t not in DEMO3]
    print(f"\nceilings: demo's three {ceiling(DEMO3):.1f} %, five medium {ceiling(MEDIUM5):.1f} %, "
          f"the {len(medium11)} medium tasks {ceiling(medium11):.1f} %")


def curve_points(curve: dict, run: str) -> tuple[list[int], list[float], dict]:
    entry = curve["runs"][run]
    steps = [p["step"] for p in entry["success"]]
    success = [100.0 * p["success"] for p in entry["success"]]
    return steps, success, entry["validation_position_error_cm"]


def learning_curves(out: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = []
    demo10 = {v: load(RESULTS / "metaworld-demo3-10demos-6000steps" / f"curve_mw3L_{v}" / "curve.json")
              for v in ("patchalign", "baseline")}
    panels.append(("demo's three tasks, 10 demos", DEMO3,
                   {v: curve_points(demo10[v], f"mw3L_{v}_s0") for v in demo10}))
    demo40 = load(RESULTS / "metaworld-demo3-40demos-6000steps" / "curve_mw3d40L" / "curve.json")
    panels.append(("demo's three tasks, 40 demos", DEMO3,
                   {v: curve_points(demo40, f"mw3d40L_{v}_s0") for v in ("patchalign", "baseline")}))
    medium = load(RESULTS / "metaworld-medium5-6000steps" / "curve_mw5L" / "curve.json")
    series = {}
    for v in ("patchalign", "baseline"):
        steps, success, val = curve_points(medium, f"mw5L_{v}_s0")
        # The curve stops at step 4000; its step-6000 point is the final evaluation's first
        # 10 episodes of evaluation seed 0, the episodes every curve point uses.
        final = load(RESULTS / "metaworld-medium5-6000steps" / f"final_mw5L_{v}_s0" / "results.json")
        series[v] = (steps + [6000], success + [first_episodes(final, MEDIUM5, medium["episodes"])], val)
    panels.append(("five medium tasks, 10 demos", MEDIUM5, series))

    fig, axes = plt.subplots(2, len(panels), figsize=(4.2 * len(panels), 6.4), sharex=True)
    for col, (title, tasks, runs) in enumerate(panels):
        top, bottom = axes[0][col], axes[1][col]
        for v, (steps, success, val) in runs.items():
            top.plot(steps, success, "o-", color=COLOURS[v], label=v)
            bottom.plot(val["model"]["steps"], val["model"]["values"], "-", color=COLOURS[v], label=v)
        top.axhline(ceiling(tasks), color="k", ls="--", lw=1, label="closed-loop ceiling")
        val = next(iter(runs.values()))[2]
        bottom.plot(val["hold_still"]["steps"], val["hold_still"]["values"], ":", color="grey", label="hold still")
        bottom.plot(val["constant_velocity"]["steps"], val["constant_velocity"]["values"], "-.", color="grey",
                    label="constant velocity")
        top.set_title(title)
        top.set_ylim(0, 105)
        bottom.set_ylim(0, None)
        bottom.set_xlabel("training step")
        if col == 0:
            top.set_ylabel("closed-loop success (%)")
            bottom.set_ylabel("held-out position error (cm)")
            top.legend(loc="lower right", fontsize=8)
            bottom.legend(loc="upper right", fontsize=8)
    fig.suptitle("Meta-World, training seed 0: 10 episodes per task x evaluation seed 0 per point", fontsize=10)
    fig.tight_layout()
    fig.savefig(out / "learning_curves.png", dpi=110)
    plt.close(fig)


def table3(out: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    paper, rows = ablate_constants()
    names = {v: rows[v][0] for v in VARIANTS}
    long = load(RESULTS / "metaworld-medium5-table3-6000steps" / "table3_6000.json")
    short = load(RESULTS / "metaworld-medium5-table3-1000steps" / "results.json")["variants"]
    x = list(range(len(VARIANTS)))

    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2), gridspec_kw={"width_ratios": [3, 2]})
    means = [long[names[v]]["mean"] for v in VARIANTS]
    left.bar([i - 0.2 for i in x], means, width=0.4, color=[COLOURS[v] for v in VARIANTS])
    for i, v in enumerate(VARIANTS):
        seeds = long[names[v]]["per_seed"]
        left.plot([i - 0.2] * len(seeds), seeds, "ko", ms=4)
        short_seeds = [100.0 * s for s in short[v]["per_seed_mean"]]
        left.bar(i + 0.2, 100.0 * short[v]["mean"], width=0.4, color=COLOURS[v], alpha=0.35)
        left.plot([i + 0.2] * len(short_seeds), short_seeds, "o", color="grey", ms=3)
    left.axhline(ceiling(MEDIUM5), color="k", ls="--", lw=1)
    handles = [Patch(color="0.35", label="6000 steps: mean of 2 training seeds"),
               Patch(color="0.35", alpha=0.35, label="1000 steps: mean of 2 training seeds"),
               Line2D([], [], color="k", marker="o", ls="", ms=4, label="each training seed"),
               Line2D([], [], color="k", ls="--", lw=1, label="closed-loop ceiling")]
    left.set_xticks(x, [names[v] for v in VARIANTS], rotation=20, ha="right", fontsize=8)
    left.set_ylabel("closed-loop success (%)")
    left.set_ylim(0, 100)
    left.set_title("Table III here: Meta-World, five medium tasks, random CLIP", fontsize=10)
    left.legend(handles=handles, fontsize=7, loc="upper left", bbox_to_anchor=(0.0, 0.88))

    order = sorted(VARIANTS, key=lambda v: -paper[v])
    right.barh(range(len(order)), [paper[v] for v in order], color=[COLOURS[v] for v in order])
    right.set_yticks(range(len(order)), [f"{k + 1}. {names[v]}" for k, v in enumerate(order)], fontsize=8)
    right.invert_yaxis()
    right.set_xlim(0, 100)
    right.set_xlabel("success (%)")
    right.set_title("the paper's Table III (RLBench), in its order", fontsize=10)
    for k, v in enumerate(order):
        right.text(paper[v] + 0.2, k, f"{paper[v]:.1f}", va="center", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "table3.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(9, 3.8))
    width = 0.16
    for j, v in enumerate(VARIANTS):
        ax.bar([i + (j - 2) * width for i in range(len(MEDIUM5))], [long[names[v]]["tasks"][t] for t in MEDIUM5],
               width=width, color=COLOURS[v], label=names[v])
    per_task_ceiling = load(CEILING)["tasks"]
    for i, t in enumerate(MEDIUM5):
        c = 100.0 * sum(per_task_ceiling[t]["successes"]) / len(per_task_ceiling[t]["successes"])
        ax.plot([i - 2.5 * width, i + 2.5 * width], [c, c], "k--", lw=1, label="closed-loop ceiling" if i == 0 else None)
    ax.set_xticks(range(len(MEDIUM5)), [t.removesuffix("-v3") for t in MEDIUM5])
    ax.set_ylabel("success (%), mean of 2 training seeds")
    ax.set_ylim(0, 125)
    ax.set_yticks(range(0, 101, 20))
    ax.set_title("Table III at 6000 steps, per task", fontsize=10)
    ax.legend(fontsize=7, ncol=6, loc="upper center")
    fig.tight_layout()
    fig.savefig(out / "table3_per_task.png", dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    print_finals()
    learning_curves(args.out)
    table3(args.out)


if __name__ == "__main__":
    main()
