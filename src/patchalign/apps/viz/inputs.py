"""What the figures show: one stored frame as a policy batch, and the policy (a checkpoint or a
fresh one)."""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from patchalign.errors import IndexOutOfRangeError, InvalidInputError

if TYPE_CHECKING:  # heavy imports stay inside the functions that need them
    from patchalign.data import EpisodeStore
    from patchalign.policy import PatchAlignPolicy, PolicyConfig


log = logging.getLogger(__name__)

# ------------------------------------------------------------------------------ inputs
@dataclass
class FrameBatch:
    """One frame of a store as a one-sample policy batch, plus what the figures label.

    Attributes:
        batch: canonical batch (docs/contracts.md), B = 1, at the policy's image size.
        cameras: names of the cameras in the batch, in order.
        display: index into ``cameras`` of the camera drawn.
        intrinsics: ``(ncam, 3, 3)`` scaled to the batch's image size, or None.
        extrinsics: ``(ncam, 4, 4)`` camera-to-world of this frame, or None.
        title: "task · episode · frame · camera" line for the figures.
    """

    batch: dict[str, Any]
    cameras: list[str]
    display: int
    intrinsics: np.ndarray | None
    extrinsics: np.ndarray | None
    title: str


def _check_index(value: int, count: int, what: str, where: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{what} must be an int, got {type(value).__name__}")
    if count == 0:
        raise IndexOutOfRangeError(f"{where} has no {what}s")
    if not 0 <= value < count:
        raise IndexOutOfRangeError(f"{what} {value} out of range: {where} has {count} {what}s (valid: 0..{count - 1})")


def frame_cameras(
    stored: Sequence[str], num_cameras: int, *, camera: str | None, trained: Sequence[str] | None
) -> tuple[list[str], int]:
    """Which cameras feed the policy and which one is drawn.

    A one-camera policy sees ``camera`` (default: its training camera, else the first stored);
    a multi-camera policy sees its training cameras (default: every stored camera) and
    ``camera`` only picks the one drawn.

    Returns:
        (camera names for the batch, index of the drawn one)
    """
    stored = list(stored)
    for name in [camera, *(trained or [])]:
        if name is not None and name not in stored:
            raise InvalidInputError(f"camera {name!r} is not in this episode; available: {stored}")
    if num_cameras == 1:
        cams = [camera or (trained[0] if trained else stored[0])]
    else:
        cams = list(trained) if trained else stored
        if len(cams) != num_cameras:
            raise InvalidInputError(f"the policy takes {num_cameras} cameras, the episode offers {cams}")
    if camera is not None and camera not in cams:
        raise InvalidInputError(f"camera {camera!r} is not one of the policy's cameras {cams}")
    return cams, cams.index(camera) if camera is not None else 0


def load_frame(
    store: EpisodeStore,
    episode: int,
    frame: int,
    *,
    cameras: Sequence[str],
    image_size: int,
    num_history: int,
    display: int = 0,
) -> FrameBatch:
    """Read one frame as a policy batch (B = 1).

    Args:
        store: the episode store.
        episode, frame: which observation (checked: the error names the valid range).
        cameras: camera names, in the policy's order.
        image_size: the policy's square input size; images are resized to it (RGB bilinear,
            xyz nearest, as the training sampler does).
        num_history: gripper states in ``gripper_history``.
        display: index into ``cameras`` of the drawn camera.
    """
    from patchalign.data.sampler import history_window
    from patchalign.policy.closed_loop import Observation, observation_batch

    _check_index(episode, len(store), "episode", f"the store {store.path}")
    meta = store.episode_meta(episode)
    _check_index(frame, meta.num_frames, "frame", f"episode {episode} ({meta.name})")
    images = store.load_frames(episode, [frame], list(cameras))
    low = store.low_dim(episode)
    height, width = images["rgb"].shape[-2:]
    # The same conversion a closed-loop policy applies to a live observation.
    obs = Observation(pose=low["proprio"][frame], instruction=meta.instruction, task=meta.task,
                      rgb=images["rgb"][0], pcd=images["pcd"][0])
    batch = observation_batch(obs, history_window(low["proprio"], frame, num_history),
                              image_size=(image_size, image_size))
    cam_ids = [meta.cameras.index(c) for c in cameras]
    intrinsics = extrinsics = None
    if "intrinsics" in low and "extrinsics" in low:
        intrinsics = np.array(low["intrinsics"][cam_ids], dtype=np.float64)
        # Pixel-centre aligned resize: u' + 0.5 = (u + 0.5) * s.
        for row, scale in ((0, image_size / width), (1, image_size / height)):
            intrinsics[:, row, :2] *= scale
            intrinsics[:, row, 2] = (intrinsics[:, row, 2] + 0.5) * scale - 0.5
        extrinsics = np.array(low["extrinsics"][frame][cam_ids], dtype=np.float64)
    title = f"{meta.task} · episode {episode} · frame {frame}/{meta.num_frames - 1} · camera {cameras[display]!r}"
    return FrameBatch(batch, list(cameras), display, intrinsics, extrinsics, title)


# ------------------------------------------------------------------------------ policy
@dataclass
class PolicySource:
    """A policy for the figures and the words that say where it came from.

    Attributes:
        policy: in eval mode; None for the default config, built by :func:`run_viz` once the
            frame is known (its workspace and image size come from the frame).
        description: for figure titles (says "untrained" for a fresh policy).
        trained_cameras: the cameras the checkpoint/preset was trained on, if known.
    """

    policy: PatchAlignPolicy | None
    description: str
    trained_cameras: list[str] | None = None


def load_policy(
    *, checkpoint: str | os.PathLike | None = None, preset: str | None = None, backbone_weights: str | None = None
) -> PolicySource:
    """The policy to visualise: a checkpoint, or a fresh (untrained, random CLIP) one.

    Without a checkpoint the policy is built from the preset's model config (or the default
    config) with ``backbone_weights="random"``; the default config's workspace and image size
    are then taken from the frame (see :func:`fresh_default_config`), so ``policy`` is None
    until :func:`run_viz` builds it.
    """
    from patchalign.policy import PatchAlignPolicy

    if checkpoint is not None and preset is not None:
        raise InvalidInputError("give --checkpoint or --preset, not both")
    if checkpoint is not None:
        from patchalign.train.checkpoint import policy_folder, read_checkpoint_config

        folder = policy_folder(checkpoint)
        overrides = {"backbone_weights": backbone_weights} if backbone_weights else {}
        policy = PatchAlignPolicy.from_pretrained(folder, **overrides).eval()
        meta = read_checkpoint_config(folder)
        cameras = (meta.get("train_config") or {}).get("data", {}).get("cameras")
        step = meta.get("step")
        what = f"checkpoint {folder.name}" + (f" (step {step})" if step is not None else "")
        return PolicySource(policy, f"{what}, fusion={policy.config.fusion}", cameras)
    if preset is not None:
        from patchalign.train.config import load_preset

        train = load_preset(preset)
        config = train.model.replace(backbone_weights="random", language_weights=None)
        policy = PatchAlignPolicy(config).eval()
        return PolicySource(
            policy, f"UNTRAINED policy (preset {preset!r}, random weights), fusion={config.fusion}",
            train.data.cameras,
        )
    return PolicySource(None, "UNTRAINED policy (default config, random weights, workspace fitted to this frame)")


def fresh_default_config(pcd: np.ndarray, gripper_xyz: np.ndarray, image_hw: tuple[int, int]) -> PolicyConfig:
    """The default PolicyConfig with random weights, sized and bounded for this frame.

    An untrained policy has no workspace of its own, and the default (RLBench) box would mark
    most other scenes invalid; the box is fitted around the frame's valid points and gripper
    (5% margin), and the image size is the frame's (rounded down to a multiple of 8).

    Args:
        pcd: ``(ncam, 3, H, W)`` world xyz (NaN invalid).
        gripper_xyz: ``(n, 3)`` gripper positions to include.
        image_hw: the frame's (H, W).
    """
    from patchalign.policy import PolicyConfig

    points = np.moveaxis(pcd, 1, -1).reshape(-1, 3)
    points = np.concatenate([points[np.isfinite(points).all(axis=1)], gripper_xyz.reshape(-1, 3)])
    lower, upper = points.min(axis=0), points.max(axis=0)
    margin = 0.05 * np.maximum(upper - lower, 0.1)
    side = min(image_hw) // 8 * 8
    if side < 8:
        raise InvalidInputError(f"image of {image_hw} pixels is too small for 8×8 patches")
    return PolicyConfig(
        backbone_weights="random", image_size=side, num_cameras=1,
        workspace_lower=tuple((lower - margin).tolist()), workspace_upper=tuple((upper + margin).tolist()),
    )
