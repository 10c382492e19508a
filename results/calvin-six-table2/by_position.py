"""Success per start position of the red block (its x on the table or the slider's shelf),
for the three tasks on the red block, per run, from the reports under EVAL/<run>/00003000.
Needs calvin_models (CALVIN's sequences give the trials' start states)."""
import json, sys
from pathlib import Path
from patchalign.envs.calvin.evaluate import initial_states_from_calvin

root = Path(sys.argv[1] if len(sys.argv) > 1 else "eval")
tasks = ["lift_red_block_slider", "rotate_red_block_right", "push_red_block_left"]
states = initial_states_from_calvin(tasks, 25)
for task in tasks:
    for report in sorted(root.glob("*_s?/00003000/results.json")):
        trials = json.loads(report.read_text())["tasks"][task]["runs"][0]["diagnostics"]
        by = {}
        for record, state in zip(trials, states[task]):
            by.setdefault(f"x={state.scene_obs[6]:.2f}", []).append(record["phase"] == "success")
        print(task, report.parent.parent.name, {k: f"{sum(v)}/{len(v)}" for k, v in sorted(by.items())})
