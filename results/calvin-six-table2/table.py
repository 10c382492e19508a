"""Table II rows from the reports under eval/ (one per run and checkpoint step): per task the
success in %, mean ± std over training seeds (ddof 0), each seed's mean in parentheses; and the
failed trials by the phase they stopped in, summed over seeds."""
import json, statistics as st, sys
from pathlib import Path
root = Path(sys.argv[1] if len(sys.argv) > 1 else "/work/runs/calvin_t2/eval")
TASKS = ["lift_red_block_slider", "open_drawer", "move_slider_right", "stack_block", "rotate_red_block_right", "push_red_block_left"]
PHASES = ["setup", "approach", "grasp", "contact", "move", "release"]
groups = {}
for report in sorted(root.glob("*_s*/0*[0-9]/results.json")):
    variant, seed = report.parent.parent.name.rsplit("_s", 1)
    groups.setdefault((variant, int(report.parent.name)), {})[int(seed)] = json.loads(report.read_text())
print("| variant | step | seeds | " + " | ".join(TASKS) + " | mean | failed trials by phase (" + ", ".join(PHASES) + ") |")
print("|---|---:|---|" + "---:|" * (len(TASKS) + 1) + "---|")
for (variant, step), by_seed in sorted(groups.items()):
    seeds = sorted(by_seed)
    per_task = {t: [100 * st.mean(by_seed[s]["tasks"][t]["successes"]) for s in seeds] for t in TASKS}
    means = [st.mean(per_task[t][i] for t in TASKS) for i in range(len(seeds))]
    phases = dict.fromkeys(PHASES, 0)
    for s in seeds:
        for t in TASKS:
            for run in by_seed[s]["tasks"][t].get("runs", []):
                for d in run["diagnostics"]:
                    if d.get("phase") in phases:
                        phases[d["phase"]] += 1
    cell = lambda v: f"{st.mean(v):.1f}" + (f" ± {st.pstdev(v):.1f}" if len(v) > 1 else "")
    seeds_txt = ",".join(map(str, seeds))
    mean_txt = f"**{cell(means)}**" + (f" ({' / '.join(f'{m:.1f}' for m in means)})" if len(means) > 1 else "")
    print(f"| {variant} | {step} | {seeds_txt} | " + " | ".join(cell(per_task[t]) for t in TASKS) + f" | {mean_txt} | "
          + " / ".join(str(phases[p]) for p in PHASES) + " |")
