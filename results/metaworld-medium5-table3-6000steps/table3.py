"""Table III at 6000 steps: per-task success on the same episodes (10 per task x evaluation
seeds 0,1,2, matched by episode seed), mean over training seeds where there are several."""
import json, sys
from pathlib import Path

R = Path(sys.argv[1]) if len(sys.argv) > 1 else Path("/work/main/results")
# Each variant's runs as (experiment folder, run name): its evaluation is FOLDER/final_NAME, its
# training metrics FOLDER/runs/NAME. PatchAlign and the baseline were trained for the
# PatchAlign-against-baseline experiment at 6000 steps; the three ablations for this one.
PAIR = "metaworld-medium5-6000steps"
ABLATIONS = "metaworld-medium5-table3-6000steps"
RUNS = {
    "3DDA baseline": [(PAIR, "mw5L_baseline_s0"), (PAIR, "mw5L_baseline_s1")],
    "Ex0 patch grid": [(ABLATIONS, "mw5L_patch_grid_s0"), (ABLATIONS, "mw5L_patch_grid_s1")],
    "Ex1 global token": [(ABLATIONS, "mw5L_global_token_s0"), (ABLATIONS, "mw5L_global_token_s1")],
    "Ex2 global injection": [(ABLATIONS, "mw5L_global_injection_s0"), (ABLATIONS, "mw5L_global_injection_s1")],
    "PatchAlign": [(PAIR, "mw5L_patchalign_s0"), (PAIR, "mw5L_patchalign_s1")],
}
TASKS = ["coffee-pull-v3", "coffee-push-v3", "push-wall-v3", "soccer-v3", "sweep-into-v3"]
EPISODES = 10


def per_task(folder):
    """{task: success % over the first EPISODES episodes of each evaluation seed}."""
    r = json.loads((folder / "results.json").read_text())
    out = {}
    for t in TASKS:
        ok = n = 0
        for run in r["tasks"][t]["runs"]:
            for seed, step in list(zip(run["seeds"], run["success_steps"]))[:EPISODES]:
                ok += step is not None
                n += 1
        assert n == EPISODES * 3, (folder, t, n)
        out[t] = 100.0 * ok / n
    return out


table = {}
for name, runs in RUNS.items():
    present = [R / folder / f"final_{run}" for folder, run in runs if (R / folder / f"final_{run}" / "results.json").is_file()]
    if not present:
        continue
    rows = [per_task(f) for f in present]
    means = [sum(r.values()) / len(TASKS) for r in rows]
    table[name] = {"tasks": {t: sum(r[t] for r in rows) / len(rows) for t in TASKS},
                   "per_seed": means, "mean": sum(means) / len(means)}
pa = table["PatchAlign"]["mean"]
print("| Task | " + " | ".join(table) + " |")
print("|---|" + "---:|" * len(table))
for t in TASKS:
    print(f"| {t} | " + " | ".join(f"{v['tasks'][t]:.1f}" for v in table.values()) + " |")
print("| **mean** | " + " | ".join(f"**{v['mean']:.1f}**" for v in table.values()) + " |")
print("| per training seed | " + " | ".join(" / ".join(f"{m:.1f}" for m in v["per_seed"]) for v in table.values()) + " |")
print("| Δ vs PatchAlign | " + " | ".join(f"{v['mean'] - pa:+.1f}" for v in table.values()) + " |")
json.dump(table, open(sys.argv[2], "w"), indent=1) if len(sys.argv) > 2 else None

# held-out error at step 6000 (the store's validation split, the same 64 samples for every run)
print()
for name, runs in RUNS.items():
    vals = []
    for f in [R / folder / "runs" / run for folder, run in runs]:
        if not (f / "metrics.jsonl").is_file():
            continue
        rows = [json.loads(l) for l in (f / "metrics.jsonl").read_text().splitlines() if l.strip()]
        val = [r for r in rows if "val/position_error_cm" in r]
        last = val[-1]
        vals.append(f"step {last['step']}: {last['val/position_error_cm']:.2f} cm / {last['val/openness_accuracy']:.3f}"
                    f" (hold-still {last['val/hold_still/position_error_cm']:.2f}, const-vel {last['val/constant_velocity/position_error_cm']:.2f},"
                    f" copy {last['val/hold_still/openness_accuracy']:.3f})")
    print(name, "; ".join(vals))
