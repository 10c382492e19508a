"""Meta-World evaluation end to end on a tiny checkpoint (needs the metaworld extra)."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from conftest import tiny_config

pytestmark = [pytest.mark.metaworld, pytest.mark.slow]


def test_one_evaluation_episode_runs_end_to_end(tmp_path):
    pytest.importorskip("metaworld")
    from patchalign import PatchAlignPolicy

    cfg = tiny_config(horizon=4, workspace_lower=(-0.6, 0.25, -0.05), workspace_upper=(0.6, 1.05, 0.6),
                      sampler="ddim", num_inference_steps=2)
    torch.manual_seed(0)
    PatchAlignPolicy(cfg).save_pretrained(tmp_path / "ckpt")
    out = tmp_path / "eval"
    # A fresh process, as a user runs it: the import order there once segfaulted (diffusers
    # imported after MuJoCo's EGL context), which an in-process call would not show.
    cmd = [sys.executable, "-m", "patchalign", "eval", "--checkpoint", str(tmp_path / "ckpt"),
           "--benchmark", "metaworld", "--tasks", "reach-v3", "--episodes", "1", "--seeds", "0",
           "--max-steps", "12", "--out", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    results = json.loads((out / "results.json").read_text())
    rates = results["tasks"]["reach-v3"]["successes"]
    assert len(rates) == 1 and 0.0 <= rates[0] <= 1.0
    run = results["tasks"]["reach-v3"]["runs"][0]
    assert run["episodes"] == 1 and run["steps"][0] <= 12
    assert (out / "results.md").read_text().count("reach-v3") >= 1 and (out / "results.png").stat().st_size > 0


def test_the_oracle_command_reports_the_ceiling_of_a_preset(tmp_path):
    """``patchalign eval --oracle``: the same report as a checkpoint's, for a perfect learner of
    the preset's training target, with the expert's own successes on the same episodes."""
    pytest.importorskip("metaworld")
    out = tmp_path / "ceiling"
    cmd = [sys.executable, "-m", "patchalign", "eval", "--oracle", "--preset", "metaworld_cpu",
           "--set", "model.image_size=48", "--benchmark", "metaworld", "--tasks", "reach-v3",
           "--episodes", "2", "--seeds", "0", "--max-steps", "120", "--out", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    results = json.loads((out / "results.json").read_text())
    assert results["checkpoint"] == "oracle" and results["meta"]["predictor"] == "oracle"
    assert results["meta"]["trajectory_target"] == "commanded" and results["meta"]["gripper"] == "linear"
    run = results["tasks"]["reach-v3"]["runs"][0]
    assert run["expert_successes"] == 2 and results["tasks"]["reach-v3"]["successes"] == [1.0]


def test_the_ceilings_episode_records_say_success_with_sensible_distances(tmp_path):
    """One ceiling episode of push-wall through ``patchalign eval --oracle``: its record says
    success, reached in order (near the puck, moved it, within the last centimetres, within the
    7 cm tolerance at the success step), with the puck at the goal and the hand at the puck;
    ``patchalign failures`` reads the report."""
    pytest.importorskip("metaworld")
    out = tmp_path / "ceiling"
    cmd = [sys.executable, "-m", "patchalign", "eval", "--oracle", "--preset", "metaworld_cpu",
           "--set", "model.image_size=48", "--tasks", "push-wall-v3", "--episodes", "1", "--seeds", "0",
           "--max-steps", "200", "--videos", "1", "--videos-of", "failures", "--out", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    run = json.loads((out / "results.json").read_text())["tasks"]["push-wall-v3"]["runs"][0]
    (record,) = run["diagnostics"]
    assert run["success_steps"][0] is not None and run["videos"] == []  # a success: no failure to film
    assert record["phase"] == "success" and record["rule"] == "push-wall-v3" and record["family"] == "push"
    assert record["near_step"] < record["grasp_step"] < record["close_step"] <= record["within_tolerance_step"]
    assert record["within_tolerance_step"] == run["success_steps"][0]
    assert record["final_object_to_goal"] <= 0.07 and record["final_object_to_goal"] == record["min_object_to_goal"]
    assert record["final_object_to_goal"] == pytest.approx(record["info_final"]["obj_to_target"], abs=1e-4)
    assert record["final_hand_to_object"] < 0.03 and record["gripper_closed_step"] is not None
    puck, goal = record["final_object"], record["final_goal"]
    assert sum((a - b) ** 2 for a, b in zip(puck, goal)) ** 0.5 <= 0.07 + 1e-3
    done = subprocess.run([sys.executable, "-m", "patchalign", "failures", "--results", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "| push-wall-v3 | 1/1 | 0 |" in done.stdout and (out / "failures.json").is_file()


def test_the_oracle_command_refuses_a_checkpoint_and_other_benchmarks():
    from patchalign.apps.evaluate import main_eval_args, run_eval
    from patchalign.errors import InvalidInputError

    with pytest.raises(InvalidInputError, match="no --checkpoint"):
        run_eval(main_eval_args(["--oracle", "--checkpoint", "x", "--tasks", "reach-v3"]))
    with pytest.raises(InvalidInputError, match="metaworld and calvin"):
        run_eval(main_eval_args(["--oracle", "--benchmark", "rlbench"]))
    with pytest.raises(InvalidInputError, match="--checkpoint is required"):
        run_eval(main_eval_args(["--tasks", "reach-v3"]))


@pytest.mark.parametrize("benchmark, field", [("rlbench", "episodes_per_task"), ("calvin", "trials_per_task")])
def test_eval_keeps_each_benchmarks_protocol_episode_count_unless_told(monkeypatch, tmp_path, benchmark, field):
    """``--episodes`` omitted: RLBench and CALVIN keep their configs' 25 (the paper's protocol)."""
    import patchalign.envs.calvin.evaluate as calvin
    import patchalign.apps.evaluate as cli
    import patchalign.envs.rlbench.evaluate as rlbench

    seen = []

    def fake_evaluate(predictor, config, *, seeds, checkpoint, **kwargs):
        seen.append(getattr(config, field))
        return {"benchmark": benchmark, "checkpoint": checkpoint, "seeds": seeds, "tasks": {}, "meta": {}}

    monkeypatch.setattr(cli, "policy_folder", lambda path, best=False: tmp_path)
    monkeypatch.setattr(cli, "train_config_of", lambda folder: {"model": {"num_history": 3, "image_size": 64}, "data": {}})
    monkeypatch.setattr(rlbench, "evaluate_rlbench", fake_evaluate)
    monkeypatch.setattr(calvin, "evaluate_calvin", fake_evaluate)

    def fake_report(results, out, title):
        (out / "results.md").write_text(title)
        return {}

    monkeypatch.setattr("patchalign.envs.report.write_report", fake_report)
    extra = []
    if benchmark == "calvin":  # the CLI checks the split and the instructions before evaluating
        (tmp_path / "split" / ".hydra").mkdir(parents=True)
        (tmp_path / "split" / ".hydra" / "merged_config.yaml").write_text("env: {}\n")
        (tmp_path / "i.json").write_text(json.dumps({t: "x" for t in calvin.CalvinEvalConfig().task_ids}))
        extra = ["--dataset-dir", str(tmp_path / "split"), "--instructions", str(tmp_path / "i.json")]
    for argv in ([], ["--episodes", "3"]):
        cli.run_eval(cli.main_eval_args(["--checkpoint", "ckpt", "--benchmark", benchmark, "--out", str(tmp_path), *extra, *argv]))
    assert seen == [25, 3]


def test_the_views_an_evaluation_renders_are_the_trained_ones(tmp_path):
    from patchalign.envs.metaworld.defaults import DEFAULT_CAMERAS
    from patchalign.envs.metaworld.evaluate import trained_cameras
    from patchalign.data import make_synthetic_store

    assert trained_cameras({"data": {"cameras": ["corner", "topview"]}}) == ("corner", "topview")
    assert trained_cameras({"model": {}, "data": {}}) == DEFAULT_CAMERAS  # a save_pretrained folder
    store = tmp_path / "store"
    make_synthetic_store(store, episodes=1, image_size=16, seed=0, mode="keyframe")
    from patchalign.data import EpisodeStore

    expected = tuple(EpisodeStore.open(store).episode_meta(0).cameras)
    assert trained_cameras({"data": {"cameras": None, "store": str(store)}}) == expected
    with pytest.raises(FileNotFoundError, match="which is not here"):
        trained_cameras({"data": {"cameras": None, "store": str(tmp_path / "gone")}})


class _TowardsTheScene:
    """A stateless planner: each sample's plan steps its hand 1 cm per waypoint towards the mean of
    its own point cloud's points above the table (objects, fixtures, arm), from its own current
    pose: it differs between episodes, and a batch answers as its samples would alone."""

    def __call__(self, batch):
        current = batch["gripper_history"][:, -1].numpy().astype("float64")
        plans = []
        for pose, pcd in zip(current, batch["pcd"].numpy()):
            points = pcd[0].reshape(3, -1).T
            points = points[np.isfinite(points).all(axis=1) & (points[:, 2] > 0.03)]
            goal = points.mean(axis=0)
            direction = (goal - pose[:3]) / max(1e-9, float(np.linalg.norm(goal - pose[:3])))
            plans.append([np.concatenate([pose[:3] + 0.01 * (i + 1) * direction, pose[3:7], [1.0]])
                          for i in range(4)])
        return np.asarray(plans)


def test_episodes_evaluated_in_lockstep_are_the_sequential_episodes():
    """The same seeds, the same frames: with a planner that reads only its own sample, episodes
    run three at a time (the last chunk partial) render exactly what they render one at a time,
    and evaluate_task reports the same outcomes."""
    pytest.importorskip("metaworld")
    from patchalign.envs.metaworld.controller import PositionController
    from patchalign.envs.metaworld.rollout import EnvConfig, RolloutConfig, _run, _run_batch, evaluate_task

    config = RolloutConfig(nhist=3, horizon=4, replan_every=2, max_steps=12)
    seeds = [11, 12, 13]
    with EnvConfig().make("push-v3", max_steps=12) as env:
        alone = [_run(env, _TowardsTheScene(), seed=s, config=config, controller=PositionController(),
                      record_video=True) for s in seeds]
    envs = [EnvConfig().make("push-v3", max_steps=12) for _ in seeds]
    try:
        together = _run_batch(envs, _TowardsTheScene(), seeds=seeds, config=config, controller=PositionController(),
                              record=[True] * 3)
    finally:
        for e in envs:
            e.close()
    for a, b in zip(alone, together):
        assert (a["seed"], a["steps"], a["predictions"]) == (b["seed"], b["steps"], b["predictions"])
        np.testing.assert_array_equal(a["frames"], b["frames"])
    assert not np.array_equal(alone[0]["frames"][-1], alone[1]["frames"][-1])  # the episodes differ

    common = dict(episodes=4, seed=0, nhist=3, horizon=4, replan_every=2, max_steps=12)
    one = evaluate_task(_TowardsTheScene, "push-v3", **common)
    three = evaluate_task(_TowardsTheScene, "push-v3", batch_episodes=3, **common)
    assert (one["seeds"], one["steps"], one["successes"]) == (three["seeds"], three["steps"], three["successes"])
    with pytest.raises(ValueError, match="workers=1"):
        evaluate_task(_TowardsTheScene, "push-v3", batch_episodes=2, workers=2, **common)
