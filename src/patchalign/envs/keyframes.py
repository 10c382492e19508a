"""Keyframe discovery for demonstrations (method spec §5, "Keypose" mode).

A keyframe-only policy (RLBench, executed by a motion planner) is trained on
the frames where something decisive happens: the gripper opens or closes, or
the arm comes to rest, plus the last frame. This module implements that rule
as the RLBench baselines use it (ARM / PerAct / 3D Diffuser Actor all share
one heuristic), in our own words:

* frame ``i`` is a keyframe when the gripper's open state differs from frame
  ``i - 1``;
* or when the arm is at rest: every joint velocity is within
  ``velocity_atol`` (rad/s) of zero, the gripper state is steady around it
  (frames ``i - 2 .. i + 1`` agree), and frame ``i`` is not one of the last
  two frames. A rest detection arms a cool-down (``rest_cooldown`` frames) during
  which no further rest frame counts, so a long pause yields one keyframe,
  not one per frame;
* the last frame is always a keyframe; frame 0 never is (it is the start);
* when the keyframe just before the last one is its immediate neighbour, it
  is dropped (the two would be the same pose).

The baselines' code reads neighbours ``i - 1`` and ``i - 2`` with Python's
negative indexing, so frames 0 and 1 silently compare against the *end* of
the demo. We clamp those neighbours to frame 0 instead: the demo starts at
rest, so frame 0 arms the cool-down just as the wrap-around does whenever the
gripper state at the end equals the start (the common case).

CALVIN has no joint velocities in the keyframe sense and no planner; its
keyframes (used to cut trajectories into segments) are gripper changes plus
the last frame: pass ``joint_velocities=None``.
"""

from __future__ import annotations

import numpy as np

# Defaults of the RLBench baselines' keyframe heuristic.
DEFAULT_VELOCITY_ATOL = 0.1  # rad/s, every joint within this of zero = at rest
DEFAULT_REST_COOLDOWN = 4  # frames after a rest keyframe during which rest is ignored

__all__ = [
    "DEFAULT_REST_COOLDOWN",
    "DEFAULT_VELOCITY_ATOL",
    "discover_keyframes",
    "keyframe_observation_frames",
]


def discover_keyframes(
    gripper_open: np.ndarray,
    joint_velocities: np.ndarray | None = None,
    *,
    velocity_atol: float = DEFAULT_VELOCITY_ATOL,
    rest_cooldown: int = DEFAULT_REST_COOLDOWN,
) -> np.ndarray:
    """Find the keyframes of one demonstration.

    Args:
        gripper_open: ``(T,)`` gripper open state per frame (RLBench: 0.0 or
            1.0; any values, compared for exact equality).
        joint_velocities: ``(T, J)`` joint velocities (rad/s), or ``None`` to
            detect gripper changes and the last frame only.
        velocity_atol: the arm is at rest when every ``|velocity| <= atol``.
        rest_cooldown: frames after a rest keyframe in which rest is ignored.

    Returns:
        ``(K,)`` int64 sorted frame indices in ``[1, T)``; empty only for a
        one-frame demo.

    Raises:
        ValueError: on wrong shapes, an empty demo or non-finite values.
    """
    gripper = np.asarray(gripper_open)
    if gripper.ndim != 1 or gripper.shape[0] == 0:
        raise ValueError(f"gripper_open: expected shape (T,) with T >= 1, got {gripper.shape}")
    num_frames = gripper.shape[0]
    if not np.isfinite(gripper.astype(np.float64)).all():
        raise ValueError("gripper_open: contains NaN or inf")
    at_rest = _rest_frames(joint_velocities, num_frames, velocity_atol)
    if rest_cooldown < 0:
        raise ValueError(f"rest_cooldown must be >= 0, got {rest_cooldown}")

    keyframes: list[int] = []
    cooldown = 0
    for i in range(num_frames):
        is_rest = (
            at_rest is not None
            and cooldown <= 0
            and bool(at_rest[i])
            and _gripper_steady(gripper, i)
        )
        cooldown = rest_cooldown if is_rest else cooldown - 1
        changed = i > 0 and gripper[i] != gripper[i - 1]
        last = i == num_frames - 1
        if i > 0 and (changed or last or is_rest):
            keyframes.append(i)
    if len(keyframes) > 1 and keyframes[-1] - 1 == keyframes[-2]:
        del keyframes[-2]
    return np.asarray(keyframes, dtype=np.int64)


def keyframe_observation_frames(keyframes: np.ndarray) -> np.ndarray:
    """The frames observed in a keyframe-only episode.

    The policy sees frame 0 and then each keyframe except the last, and its
    target at step t is the pose at ``keyframes[t]``; so observation t is at
    ``[0, k_0, ..., k_{K-2}][t]``.

    Args:
        keyframes: ``(K,)`` sorted keyframe indices (all > 0).

    Returns:
        ``(K,)`` int64 frame indices of the observations.
    """
    kf = np.asarray(keyframes, dtype=np.int64)
    if kf.ndim != 1 or kf.size == 0:
        raise ValueError(f"keyframes: expected a non-empty (K,) array, got shape {kf.shape}")
    if kf[0] <= 0 or (np.diff(kf) <= 0).any():
        raise ValueError(f"keyframes: expected strictly increasing indices > 0, got {kf.tolist()}")
    return np.concatenate([[0], kf[:-1]]).astype(np.int64)


def _rest_frames(joint_velocities: np.ndarray | None, num_frames: int, atol: float) -> np.ndarray | None:
    """``(T,)`` bool: every joint velocity within ``atol`` of zero."""
    if joint_velocities is None:
        return None
    vel = np.asarray(joint_velocities, dtype=np.float64)
    if vel.ndim != 2 or vel.shape[0] != num_frames:
        raise ValueError(f"joint_velocities: expected shape (T={num_frames}, J), got {vel.shape}")
    if not np.isfinite(vel).all():
        raise ValueError("joint_velocities: contains NaN or inf")
    if atol < 0:
        raise ValueError(f"velocity_atol must be >= 0, got {atol}")
    return np.all(np.abs(vel) <= atol, axis=1)


def _gripper_steady(gripper: np.ndarray, i: int) -> bool:
    """Frames ``i - 2 .. i + 1`` share one gripper state (neighbours clamped at 0).

    The last two frames never count as rest (the baselines require
    ``i < T - 2``: the final approach is covered by the last-frame rule).
    """
    num_frames = gripper.shape[0]
    if i >= num_frames - 2:
        return False
    prev1, prev2 = max(i - 1, 0), max(i - 2, 0)
    return bool(gripper[i] == gripper[i + 1] == gripper[prev1] == gripper[prev2])
