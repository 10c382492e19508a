"""``patchalign demo``: its budget plan, and (slow) the whole command on a small budget."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest

from patchalign.apps.demo import MAX_STEPS, SCHEDULE_PLANS, STARTUP_SECONDS, plan_training_minutes


def test_training_gets_what_the_evaluations_and_start_up_leave():
    # 30 minutes, 2 spent, evaluation 3 minutes per variant.
    side_by_side = plan_training_minutes(1800, 120, 180, variants=2, parallel=True)
    assert side_by_side == pytest.approx((1800 - 120 - 180 - STARTUP_SECONDS) / 60)
    one_after_the_other = plan_training_minutes(1800, 120, 180, variants=2, parallel=False)
    assert one_after_the_other == pytest.approx((1800 - 120 - 2 * (180 + STARTUP_SECONDS)) / 2 / 60)
    # Planned wall time = spent + rounds x (training + evaluation + start-up) = the budget.
    assert 120 + 2 * (one_after_the_other * 60 + 180 + STARTUP_SECONDS) == pytest.approx(1800)
    # A budget already spent still trains a little (and says so in its plan line).
    assert plan_training_minutes(600, 590, 300, variants=1, parallel=False) == 0.5


@pytest.mark.slow
@pytest.mark.metaworld
def test_demo_runs_within_its_budget(tmp_path):
    pytest.importorskip("metaworld")
    budget_minutes = 3.0
    tic = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "patchalign", "demo", "--tasks", "drawer-close-v3", "--demos", "2", "--episodes", "1",
         "--budget-minutes", str(budget_minutes), "--out", str(tmp_path / "demo")],
        capture_output=True, text=True, timeout=900,
    )
    wall = time.monotonic() - tic
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "| drawer-close-v3 |" in proc.stdout and "training steps: patchalign" in proc.stdout, proc.stdout
    assert (tmp_path / "demo" / "runs" / "baseline" / "eval" / "results.json").is_file()
    # each trainer plans its schedule from its share of the budget, up to the demo's cap (the plan
    # itself, after warm-up, is tested in test_train.py; this budget may end inside the warm-up)
    for variant in ("patchalign", "baseline"):
        run = tmp_path / "demo" / "runs" / variant
        config = json.loads((run / "train_config.json").read_text())
        assert (config["schedule_horizon"], config["max_steps"]) == ("budget", MAX_STEPS)
        # both publish their plans to one folder, so both end at the slower one's
        assert config["schedule_peers"] == str(tmp_path / "demo" / "runs" / SCHEDULE_PLANS)
        summary = json.loads((run / "train_summary.json").read_text())
        assert summary["step"] <= summary["schedule_end"] <= MAX_STEPS, summary
    assert wall < 1.1 * budget_minutes * 60 + 30, wall  # + the interpreter's own start


def test_the_evaluation_plan_scales_one_lockstep_batch_to_every_batch_and_the_full_limit():
    from patchalign.apps.demo import EPISODE_STEPS, EVAL_MARGIN, planned_eval_seconds
    from patchalign.envs.metaworld.evaluate import METAWORLD_BATCH_EPISODES

    # 20 episodes per task in batches of 10: two batches per task, each the whole step limit.
    assert METAWORLD_BATCH_EPISODES == 10
    planned = planned_eval_seconds(probe_s=12.0, probe_steps=60, tasks=2, episodes=20)
    assert planned == pytest.approx(EVAL_MARGIN * 12.0 * EPISODE_STEPS / 60 * 2 * 2)
    # a partial last batch still costs a batch
    assert planned_eval_seconds(12.0, 60, 1, 11) == planned_eval_seconds(12.0, 60, 1, 20)
    assert planned_eval_seconds(12.0, 60, 1, 10) == pytest.approx(planned_eval_seconds(12.0, 60, 1, 20) / 2)
