"""Training metrics and logs: action errors, trivial-predictor references, and the loggers.

Validation reports the sampled actions' errors (:func:`position_rotation_openness_errors`) and,
on the same samples and through the same function, the errors of trivial predictors built from
the gripper history alone (:data:`TRIVIAL_PREDICTORS`): a model's position error means little
until it is set against "do not move" and "keep moving as before".

Logging goes through :class:`MetricLogger` so the trainer has one call per event; on ranks
other than 0 it is disabled and does nothing.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any, Callable

import torch

from patchalign.geometry import quaternion_angle_distance

log = logging.getLogger(__name__)


# A target openness this close to the 0.5 threshold is no gripper command (Meta-World's expert
# gives grab effort 0 on reach: openness 0.5): either side of the threshold is right for it.
UNDECIDED_OPENNESS = 1e-3


def position_rotation_openness_errors(pred: torch.Tensor, target: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per-sample errors of predicted actions ``(B, L, 8)`` against targets ``(B, L, 8)``.

    Returns ``(B,)`` tensors: ``position_error_cm`` (mean over L of the Euclidean error, cm),
    ``rotation_error_deg`` (mean geodesic angle) and ``openness_accuracy`` (the share of the L
    poses whose openness falls on the target's side of 0.5; a target at 0.5, which commands
    neither side, counts as right).
    """
    pos = (pred[..., :3] - target[..., :3]).norm(dim=-1).mean(-1) * 100
    rot = torch.rad2deg(quaternion_angle_distance(pred[..., 3:7], target[..., 3:7], order="xyzw")).mean(-1)
    undecided = (target[..., 7] - 0.5).abs() < UNDECIDED_OPENNESS
    opened = (((pred[..., 7] > 0.5) == (target[..., 7] > 0.5)) | undecided).float().mean(-1)
    return {"position_error_cm": pos, "rotation_error_deg": rot, "openness_accuracy": opened}


def hold_still_actions(gripper_history: torch.Tensor, horizon: int) -> torch.Tensor:
    """Every one of the ``horizon`` target poses = the current pose.

    Args:
        gripper_history: ``(B, nhist, 8)`` oldest first, current last (xyz, quaternion xyzw, openness).
        horizon: L, the number of predicted poses.

    Returns:
        ``(B, L, 8)``. Its openness part is the copy-openness predictor.
    """
    return gripper_history[:, -1:].expand(-1, horizon, -1).clone()


def constant_velocity_actions(gripper_history: torch.Tensor, horizon: int) -> torch.Tensor:
    """Positions extrapolated linearly from the last two history poses, rotation and openness held.

    ``pose_k = p_t + k (p_t - p_{t-1})`` for k = 1..L. With a single history pose there is no
    velocity to extrapolate, so this is :func:`hold_still_actions`.

    Args:
        gripper_history: ``(B, nhist, 8)`` oldest first, current last.
        horizon: L.

    Returns:
        ``(B, L, 8)``.
    """
    pred = hold_still_actions(gripper_history, horizon)
    if gripper_history.shape[1] < 2:
        return pred
    velocity = gripper_history[:, -1, :3] - gripper_history[:, -2, :3]  # (B, 3) per history step
    k = torch.arange(1, horizon + 1, dtype=gripper_history.dtype, device=gripper_history.device)
    pred[..., :3] = gripper_history[:, -1:, :3] + k[None, :, None] * velocity[:, None, :]
    return pred


# Name -> predictor (gripper_history (B, nhist, 8), horizon L) -> (B, L, 8); validation logs
# ``val/<name>/<metric>`` for each, and ``val/beats_<name>`` for the model's position error.
TRIVIAL_PREDICTORS: dict[str, Callable[[torch.Tensor, int], torch.Tensor]] = {
    "hold_still": hold_still_actions,
    "constant_velocity": constant_velocity_actions,
}


def trivial_predictions(gripper_history: torch.Tensor, horizon: int) -> dict[str, torch.Tensor]:
    """``{name: (B, L, 8)}`` of every :data:`TRIVIAL_PREDICTORS` entry, from the batch alone."""
    return {name: predict(gripper_history, horizon) for name, predict in TRIVIAL_PREDICTORS.items()}


def beats_trivial_flags(values: dict[str, float], prefix: str = "val/") -> dict[str, float]:
    """``{prefix + "beats_<name>": 1.0 | 0.0}``: whether the model's mean position error is
    strictly lower than each trivial predictor's (empty without the model's error)."""
    model = values.get(f"{prefix}position_error_cm")
    if model is None:
        return {}
    flags = {}
    for name in TRIVIAL_PREDICTORS:
        reference = values.get(f"{prefix}{name}/position_error_cm")
        if reference is not None:
            flags[f"{prefix}beats_{name}"] = float(model < reference)
    return flags


class MetricLogger:
    def __init__(self, out_dir: Path, config: Any, *, enabled: bool = True):
        self.enabled = enabled
        self.writer = None
        self.wandb = None
        self.jsonl = None
        if not enabled:
            return
        out_dir.mkdir(parents=True, exist_ok=True)
        self.jsonl = open(out_dir / "metrics.jsonl", "a", encoding="utf-8")
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(log_dir=str(out_dir / "tensorboard"))
        except ImportError:  # tensorboard is a core dependency, but never fail a run on logging
            log.warning("tensorboard is not importable: scalars go to metrics.jsonl only")
        if getattr(config, "wandb", False):
            try:
                import wandb

                self.wandb = wandb.init(project="patchalign", config=config.to_dict(), dir=str(out_dir))
            except ImportError:
                log.warning("wandb requested but not installed: pip install 'patchalign[wandb]'")

    def log(self, scalars: dict[str, float], step: int) -> None:
        if not self.enabled or not scalars:
            return
        for key, value in scalars.items():
            if self.writer is not None:
                self.writer.add_scalar(key, value, step)
        if self.wandb is not None:
            self.wandb.log(scalars, step=step)
        self.jsonl.write(json.dumps({"step": step, **scalars}) + "\n")
        self.jsonl.flush()

    def progress(self, total: int, initial: int):
        if not self.enabled:
            return None
        from tqdm.auto import tqdm

        return tqdm(total=total, initial=initial, desc="train", unit="step", dynamic_ncols=True)

    def close(self) -> None:
        if not self.enabled:
            return
        if self.writer is not None:
            self.writer.close()
        if self.wandb is not None:
            self.wandb.finish()
        if self.jsonl is not None:
            self.jsonl.close()
