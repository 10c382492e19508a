"""Checks of a policy batch against the canonical layout (docs/contracts.md).

Every violation raises a ValueError/TypeError that names the key, the shape or value found
and what was expected: a policy must never silently train on a wrong layout.
"""

from __future__ import annotations

from typing import Any

import torch

from patchalign.geometry import check_unit_quaternion
from patchalign.configuration import PolicyConfig


def _tensor(batch: dict[str, Any], key: str) -> torch.Tensor:
    if key not in batch:
        raise KeyError(f"batch is missing {key!r} (has {sorted(batch)})")
    value = batch[key]
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"batch[{key!r}] must be a torch.Tensor, got {type(value).__name__}")
    if not value.is_floating_point():
        hint = " (uint8 images: divide by 255 to get floats in [0, 1])" if key == "rgb" else ""
        raise TypeError(f"batch[{key!r}] must be floating point, got {value.dtype}{hint}")
    return value


def _check_poses(poses: torch.Tensor, key: str) -> None:
    if not torch.isfinite(poses).all():
        raise ValueError(f"batch[{key!r}] contains NaN or inf")
    check_unit_quaternion(poses[..., 3:7], name=f"batch[{key!r}] quaternion (xyzw, columns 3:7)")
    openness = poses[..., 7]
    if (openness < 0).any() or (openness > 1).any():
        raise ValueError(f"batch[{key!r}] openness (column 7) must be in [0, 1], found "
                         f"[{openness.min().item():.3f}, {openness.max().item():.3f}]")


def validate_batch(batch: dict[str, Any], config: PolicyConfig, *, training: bool) -> int:
    """Validate ``batch`` for ``config``; returns the batch size B."""
    rgb, pcd = _tensor(batch, "rgb"), _tensor(batch, "pcd")
    expected = (config.num_cameras, 3, config.image_size, config.image_size)
    if rgb.dim() != 5 or tuple(rgb.shape[1:]) != expected:
        raise ValueError(f"batch['rgb'] must have shape (B, {', '.join(map(str, expected))}), got {tuple(rgb.shape)}")
    if pcd.shape != rgb.shape:
        raise ValueError(f"batch['pcd'] shape {tuple(pcd.shape)} must equal batch['rgb'] shape {tuple(rgb.shape)}")
    b = rgb.shape[0]
    if b == 0:
        raise ValueError("empty batch")
    if not torch.isfinite(rgb).all() or rgb.min() < 0 or rgb.max() > 1:
        raise ValueError(
            f"batch['rgb'] must be finite floats in [0, 1], found [{rgb.min().item():.3f}, {rgb.max().item():.3f}]"
        )
    instructions = batch.get("instruction")
    if not isinstance(instructions, (list, tuple)) or len(instructions) != b:
        raise ValueError(f"batch['instruction'] must be a list of {b} strings, got {type(instructions).__name__}")
    if not all(isinstance(s, str) for s in instructions):
        raise TypeError("batch['instruction'] must hold strings")
    history = _tensor(batch, "gripper_history")
    if tuple(history.shape) != (b, config.num_history, 8):
        raise ValueError(f"batch['gripper_history'] must have shape ({b}, {config.num_history}, 8), got {tuple(history.shape)}")
    _check_poses(history, "gripper_history")
    if training:
        action = _tensor(batch, "action")
        if tuple(action.shape) != (b, config.horizon, 8):
            raise ValueError(f"batch['action'] must have shape ({b}, {config.horizon}, 8), got {tuple(action.shape)}")
        _check_poses(action, "action")
    shift = batch.get("scene_shift")
    if shift is not None:
        if not isinstance(shift, torch.Tensor) or tuple(shift.shape) != (b, 3) or not torch.isfinite(shift).all():
            raise ValueError(f"batch['scene_shift'] must be a finite ({b}, 3) tensor of metres, got "
                             f"{tuple(shift.shape) if isinstance(shift, torch.Tensor) else type(shift).__name__}")
    features = batch.get("backbone_features")
    if features is not None and not isinstance(features, dict):
        raise TypeError("batch['backbone_features'] must be a dict {level: (B, ncam, C, h, w)}")
    return b
