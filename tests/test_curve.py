"""``patchalign curve``: which checkpoints a curve evaluates, and its figure."""

import json

import pytest

from patchalign.apps.curve import mean_success, plot_curve, step_checkpoints
from patchalign.train.checkpoint import STATE_NAME


def _run(tmp_path, steps, incomplete=()):
    run = tmp_path / "run"
    for step in (*steps, *incomplete):
        folder = run / "checkpoints" / f"{step:08d}"
        folder.mkdir(parents=True)
        if step not in incomplete:
            (folder / STATE_NAME).write_text("x")
    return run


def test_step_checkpoints_lists_complete_ones_and_names_missing_steps(tmp_path):
    run = _run(tmp_path, [250, 500, 1000], incomplete=[750])
    assert list(step_checkpoints(run, None)) == [250, 500, 1000]
    assert step_checkpoints(run, [1000, 250])[250].name == "00000250"
    with pytest.raises(ValueError, match=r"no complete checkpoint at step\(s\) \[750\]"):
        step_checkpoints(run, [250, 750])


def test_mean_success_averages_over_tasks_and_seeds():
    results = {"tasks": {"a": {"successes": [1.0, 0.5]}, "b": {"successes": [0.0, 0.5]}}}
    assert mean_success(results) == 0.5


def test_curve_figure_draws_runs_ceiling_and_trivial_references(tmp_path):
    curve = {"tasks": ["a"], "seeds": [0], "episodes": 2, "ceiling": 1.0, "runs": {"r": {
        "label": "patchalign (seed 0)", "success": [{"step": 250, "success": 0.5}, {"step": 500, "success": 1.0}],
        "validation_position_error_cm": {"model": {"steps": [250, 500], "values": [3.0, 2.0]},
                                         "hold_still": {"steps": [250, 500], "values": [9.5, 9.5]}}}}}
    plot_curve(curve, tmp_path / "curve.png")
    assert (tmp_path / "curve.png").stat().st_size > 1000
    json.dumps(curve)


def test_first_reaching_takes_the_first_step_at_or_above_each_level():
    from patchalign.apps.curve import first_reaching, format_levels

    points = [  # out of order on purpose; 50 % is reached at 1500, lost at 2000, reached again
        {"step": 2000, "success": 0.42, "train_seconds": 1200.0, "position_error_cm": 2.0},
        {"step": 500, "success": 0.10, "train_seconds": 300.0, "position_error_cm": 4.0},
        {"step": 1500, "success": 0.50, "train_seconds": 900.0, "position_error_cm": 2.5},
        {"step": 1000, "success": 0.3, "train_seconds": None, "position_error_cm": None},
    ]
    reached = first_reaching(points, [30, 40, 50, 60])
    assert reached["30"]["step"] == 1000 and reached["30"]["train_minutes"] is None
    assert reached["40"] == {"step": 1500, "success": 0.5, "position_error_cm": 2.5, "train_minutes": 15.0}
    assert reached["50"]["step"] == 1500
    assert reached["60"] is None
    line = format_levels("patchalign (seed 0)", reached)
    assert line == ("patchalign (seed 0): 30 % at step 1000 (training time unknown), 40 % at step 1500 (15.0 min), "
                    "50 % at step 1500 (15.0 min), 60 % not reached")
    with pytest.raises(ValueError, match="percentages"):
        first_reaching(points, [50, 150])


def test_checkpoint_train_seconds_reads_the_trainer_clock(tmp_path):
    import torch

    from patchalign.apps.curve import checkpoint_train_seconds, value_at_step

    folder = tmp_path / "00000500"
    folder.mkdir()
    torch.save({"step": 500, "train_seconds": 123.5}, folder / STATE_NAME)
    assert checkpoint_train_seconds(folder) == 123.5
    torch.save({"step": 500}, folder / STATE_NAME)  # a checkpoint from before the clock was kept
    assert checkpoint_train_seconds(folder) is None
    assert value_at_step(([250, 500], [3.0, 2.0]), 500) == 2.0
    assert value_at_step(([250, 500], [3.0, 2.0]), 750) is None
    assert value_at_step(None, 500) is None


def _parse_curve(argv):
    import argparse

    from patchalign.apps.curve import register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    return parser.parse_args(["curve", *argv])


def test_calvin_curve_evaluates_each_checkpoint_with_the_protocol_and_reuses_reports(tmp_path, monkeypatch):
    """The CALVIN curve builds each checkpoint's evaluation from its own configuration with the
    paper's protocol (25 trials, 360 steps), writes one report per step, and on a second run
    reuses them instead of evaluating again."""
    import torch

    from patchalign.apps.curve import run_curve
    from patchalign.envs.calvin import evaluate as calvin_eval
    from patchalign.envs import predictors
    from patchalign.envs.calvin.evaluate import CalvinEvalConfig

    train_config = {"model": {"fusion": "baseline", "num_history": 3, "image_size": 64}, "data": {}, "seed": 1}
    run = _run(tmp_path, [250, 500])
    (run / "train_config.json").write_text(json.dumps(train_config))
    for step in (250, 500):
        folder = run / "checkpoints" / f"{step:08d}"
        torch.save({"train_seconds": 0.24 * step}, folder / STATE_NAME)
        (folder / "config.json").write_text(json.dumps({"config": train_config["model"], "train_config": train_config}))
    split = tmp_path / "split"
    (split / ".hydra").mkdir(parents=True)
    (split / ".hydra" / "merged_config.yaml").write_text("env: {}\n")
    tasks = list(CalvinEvalConfig().task_ids)
    (tmp_path / "instructions.json").write_text(json.dumps({t: f"do {t}" for t in tasks}))
    calls = []

    def fake_evaluate(predictor, config, *, seeds, checkpoint):
        calls.append((predictor, config, checkpoint))
        rate = 0.5 if checkpoint.endswith("250") else 1.0
        return {"benchmark": "calvin", "checkpoint": checkpoint, "seeds": list(seeds), "meta": {"max_steps": config.max_steps},
                "tasks": {t: {"successes": [rate] * len(seeds), "episodes": config.trials_per_task} for t in config.task_ids}}

    monkeypatch.setattr(calvin_eval, "evaluate_calvin", fake_evaluate)
    monkeypatch.setattr(predictors, "CheckpointPredictor", lambda folder, **kw: ("predictor", folder, kw["precision"]))
    argv = ["--benchmark", "calvin", "--runs", str(run), "--dataset-dir", str(split), "--out", str(tmp_path / "curve"),
            "--instructions", str(tmp_path / "instructions.json"), "--precision", "fp32"]
    assert run_curve(_parse_curve(argv)) == 0
    assert [c[2][-8:] for c in calls] == ["00000250", "00000500"]
    for predictor, config, checkpoint in calls:
        assert predictor == ("predictor", checkpoint, "fp32")
        assert (config.trials_per_task, config.max_steps, config.nhist, config.image_size) == (25, 360, 3, (64, 64))
        assert config.dataset_dir == str(split) and config.instructions["open_drawer"] == "do open_drawer"
    curve = json.loads((tmp_path / "curve" / "curve.json").read_text())
    assert (curve["benchmark"], curve["tasks"], curve["episodes"], curve["max_steps"]) == ("calvin", tasks, 25, 360)
    points = curve["runs"][str(run)]["success"]
    assert [(p["step"], p["success"], p["train_seconds"]) for p in points] == [(250, 0.5, 60.0), (500, 1.0, 120.0)]
    assert curve["runs"][str(run)]["label"] == "baseline (seed 1)"
    assert (tmp_path / "curve" / "run" / "00000500" / "results.json").is_file()

    calls.clear()
    assert run_curve(_parse_curve(argv)) == 0
    assert calls == []  # every report reused
    assert json.loads((tmp_path / "curve" / "curve.json").read_text())["runs"][str(run)]["success"] == points


def test_curve_checks_its_benchmark_inputs_before_reading_runs(tmp_path):
    from patchalign.apps.curve import run_curve

    missing_run = str(tmp_path / "no_run")
    with pytest.raises(ValueError, match="data set split"):
        run_curve(_parse_curve(["--benchmark", "calvin", "--runs", missing_run, "--out", str(tmp_path / "c")]))
    with pytest.raises(ValueError, match="--tasks is required"):
        run_curve(_parse_curve(["--runs", missing_run, "--out", str(tmp_path / "c")]))
