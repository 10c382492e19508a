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
