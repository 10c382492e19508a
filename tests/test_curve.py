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
