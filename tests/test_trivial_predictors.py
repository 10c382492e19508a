"""Trivial predictors beside the validation numbers: known values and the validation plot
(the trainer's keys are checked in test_train.py, beside its tiny runs).

The hand-built batch moves in a straight line at constant velocity with coordinates that are
exact binary fractions, so the constant-velocity error is exactly zero and the hold-still error
is an exact number.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from patchalign.train.metrics import (
    TRIVIAL_PREDICTORS,
    beats_trivial_flags,
    constant_velocity_actions,
    hold_still_actions,
    position_rotation_openness_errors,
    trivial_predictions,
)

NHIST, L = 3, 4
VELOCITY = torch.tensor([3 / 64, 4 / 64, 0.0])  # 5/64 m per step: 7.8125 cm
IDENTITY = torch.tensor([0.0, 0.0, 0.0, 1.0])
QUARTER_TURN_Z = torch.tensor([0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5)])  # xyzw, 90 degrees about z


def straight_line_batch() -> tuple[torch.Tensor, torch.Tensor]:
    """``(gripper_history (2, NHIST, 8), action (2, L, 8))``.

    Sample 0 moves at ``VELOCITY`` (history frames 0..2, targets 3..6), turns by 90 degrees at
    the targets and closes the gripper for the last two of them. Sample 1 stands still, closed.
    """
    base = torch.tensor([0.5, -0.25, 1.0])
    frames = torch.arange(NHIST + L, dtype=torch.float32)
    moving = torch.zeros(NHIST + L, 8)
    moving[:, :3] = base + frames[:, None] * VELOCITY
    moving[:NHIST, 3:7] = IDENTITY
    moving[NHIST:, 3:7] = QUARTER_TURN_Z
    moving[:, 7] = torch.tensor([1.0, 1, 1, 1, 1, 0, 0])
    still = torch.zeros(NHIST + L, 8)
    still[:, :3] = base
    still[:, 3:7] = IDENTITY
    poses = torch.stack([moving, still])
    return poses[:, :NHIST], poses[:, NHIST:]


def test_hold_still_repeats_the_current_pose():
    history, _ = straight_line_batch()
    pred = hold_still_actions(history, L)
    assert pred.shape == (2, L, 8)
    assert torch.equal(pred, history[:, -1:].expand(-1, L, -1))


def test_known_errors_on_straight_line_motion():
    history, target = straight_line_batch()
    errors = {name: position_rotation_openness_errors(pred, target)
              for name, pred in trivial_predictions(history, L).items()}
    assert set(errors) == set(TRIVIAL_PREDICTORS) == {"hold_still", "constant_velocity"}
    # Constant velocity: exact on the straight line, for both samples.
    assert errors["constant_velocity"]["position_error_cm"].tolist() == [0.0, 0.0]
    # Hold still: k * 7.8125 cm at k = 1..4, mean 2.5 * 7.8125.
    assert errors["hold_still"]["position_error_cm"].tolist() == [19.53125, 0.0]
    for name in TRIVIAL_PREDICTORS:
        # Both hold the rotation (a quarter turn away for sample 0) and copy the openness (the
        # copy-openness predictor: right on 2 of sample 0's 4 targets, all of sample 1's).
        assert errors[name]["rotation_error_deg"].tolist() == pytest.approx([90.0, 0.0], abs=1e-4)
        assert errors[name]["openness_accuracy"].tolist() == [0.5, 1.0]


def test_openness_accuracy_counts_an_undecided_target_as_right():
    # targets: close (0), open (1), no command (0.5, Meta-World reach's grab effort 0)
    target = torch.zeros(1, 3, 8)
    target[..., 3:7] = torch.tensor([0.0, 0.0, 0.0, 1.0])
    target[0, :, 7] = torch.tensor([0.0, 1.0, 0.5])
    pred = target.clone()
    pred[0, :, 7] = torch.tensor([0.9, 0.9, 0.9])  # wrong, right, either is right
    assert position_rotation_openness_errors(pred, target)["openness_accuracy"].tolist() == [pytest.approx(2 / 3)]
    pred[0, 2, 7] = 0.1
    assert position_rotation_openness_errors(pred, target)["openness_accuracy"].tolist() == [pytest.approx(2 / 3)]
    pred[0, 0, 7] = 0.2
    assert position_rotation_openness_errors(pred, target)["openness_accuracy"].tolist() == [1.0]


def test_constant_velocity_extrapolates_linearly_and_needs_two_poses():
    history, _ = straight_line_batch()
    pred = constant_velocity_actions(history, L)
    steps = torch.arange(1, L + 1, dtype=torch.float32)[:, None]
    assert torch.equal(pred[0, :, :3], history[0, -1, :3] + steps * VELOCITY)
    assert torch.equal(pred[..., 3:], history[:, -1:, 3:].expand(-1, L, -1))  # rotation, openness held
    single = history[:, -1:]
    assert torch.equal(constant_velocity_actions(single, L), hold_still_actions(single, L))


def test_beats_flags_compare_the_position_error():
    values = {"val/position_error_cm": 2.0, "val/hold_still/position_error_cm": 3.0,
              "val/constant_velocity/position_error_cm": 2.0}
    assert beats_trivial_flags(values) == {"val/beats_hold_still": 1.0, "val/beats_constant_velocity": 0.0}
    assert beats_trivial_flags({"val/hold_still/position_error_cm": 3.0}) == {}  # no sampled actions


def _write_metrics(run_dir: Path, model_values: list[float], hold_still: float, constant_velocity: float) -> None:
    run_dir.mkdir(parents=True)
    rows = [{"step": 1, "train/loss": 1.0}]
    rows += [{"step": 10 * (i + 1), "val/position_error_cm": v, "val/hold_still/position_error_cm": hold_still,
              "val/constant_velocity/position_error_cm": constant_velocity} for i, v in enumerate(model_values)]
    (run_dir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_validation_plot_reads_and_draws_the_trivial_references(tmp_path):
    pytest.importorskip("matplotlib")
    from patchalign.apps.ablate import plot, validation_curves

    run = tmp_path / "patchalign" / "seed0"
    _write_metrics(run, [5.0, 3.0], hold_still=4.0, constant_velocity=6.0)
    curves = validation_curves(run)
    assert curves == {"model": ([10, 20], [5.0, 3.0]), "hold_still": ([10, 20], [4.0, 4.0]),
                      "constant_velocity": ([10, 20], [6.0, 6.0])}
    assert validation_curves(tmp_path / "missing") == {}
    results = {"tasks": ["reach"], "variants": {"patchalign": {"per_task_mean": {"reach": 0.5},
                                                               "per_task": {"reach": [0.5]}}}}
    plot(results, {"patchalign": {0: run}}, tmp_path)
    assert (tmp_path / "validation.png").stat().st_size > 0
