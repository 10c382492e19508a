"""Meta-World evaluation end to end on a tiny checkpoint (needs the metaworld extra)."""

import json

import pytest
import torch

from conftest import tiny_config

pytestmark = [pytest.mark.metaworld, pytest.mark.slow]


def test_one_evaluation_episode_runs_end_to_end(tmp_path):
    pytest.importorskip("metaworld")
    from patchalign import PatchAlignPolicy
    from patchalign.eval.cli import main_eval_args, run_eval

    cfg = tiny_config(horizon=4, workspace_lower=(-0.6, 0.25, -0.05), workspace_upper=(0.6, 1.05, 0.6),
                      sampler="ddim", num_inference_steps=2)
    torch.manual_seed(0)
    PatchAlignPolicy(cfg).save_pretrained(tmp_path / "ckpt")
    out = tmp_path / "eval"
    args = main_eval_args(["--checkpoint", str(tmp_path / "ckpt"), "--benchmark", "metaworld",
                           "--tasks", "reach-v3", "--episodes", "1", "--seeds", "0", "--max-steps", "12",
                           "--out", str(out)])
    assert run_eval(args) == 0
    results = json.loads((out / "results.json").read_text())
    rates = results["tasks"]["reach-v3"]["successes"]
    assert len(rates) == 1 and 0.0 <= rates[0] <= 1.0
    run = results["tasks"]["reach-v3"]["runs"][0]
    assert run["episodes"] == 1 and run["steps"][0] <= 12
    assert (out / "results.md").read_text().count("reach-v3") >= 1 and (out / "results.png").stat().st_size > 0
