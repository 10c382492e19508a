"""Re-validate the budget-schedule demo's checkpoints (4ed63eb) with the corrected openness metric (0eabb61).

Usage: python reval_openness.py DEMO_OUT OUT.json, where DEMO_OUT is the folder that demo's
`patchalign demo --out` wrote (its runs/patchalign and runs/baseline hold the checkpoints).
"""
import json, sys, tempfile
from pathlib import Path
import torch
torch.set_num_threads(1)
from patchalign.train.config import TrainConfig
from patchalign.train.trainer import Trainer
out = {}
for v, steps in (("patchalign", (500, 1500, 2960)), ("baseline", (500, 1500, 4932))):
    run = Path(sys.argv[1]) / "runs" / v
    cfg = TrainConfig.load(run / "train_config.json")
    for s in steps:
        t = Trainer(cfg, Path(tempfile.mkdtemp()), resume=run / "checkpoints" / f"{s:08d}")
        val = t.validate()
        old = [json.loads(l) for l in open(run / "metrics.jsonl") if '"val/openness_accuracy"' in l and json.loads(l)["step"] == s][0]
        row = {"step": s, "openness_now": val["val/openness_accuracy"], "openness_logged": old["val/openness_accuracy"],
               "copy_now": val["val/hold_still/openness_accuracy"], "copy_logged": old["val/hold_still/openness_accuracy"],
               "position_cm_now": val["val/position_error_cm"], "position_cm_logged": old["val/position_error_cm"]}
        print(v, row, flush=True)
        out.setdefault(v, []).append(row)
json.dump(out, open(sys.argv[2], "w"), indent=1)
