"""Tracking absolute end-effector targets with Meta-World's delta actions.

The policy predicts absolute poses (xyz, quaternion, openness; method.md
§5, trajectory mode), while Meta-World moves the hand by
deltas: each step the hand target shifts by ``0.01 m x action`` per axis,
with every action component clipped to [-1, 1], and the 4th component drives
the fingers. This module turns a target position and openness into that
4-d action. Orientation is fixed in Meta-World, so the quaternion of a
target is not used.

Position: a proportional step towards the target, ``a = gain * (target -
reference) / 0.01``, clipped per axis. The reference should be the
tool-centre point's *setpoint* (``MetaWorldEnv.tcp_setpoint``, where the
hand is being pulled to), not the measured TCP: the hand lags its mocap
target by up to 3.5 cm, so a controller on the lagging TCP keeps pushing the
target on after it has passed, an integrator that overshoots and rings
(tests/test_controller.py holds the tracking to millimetres). On the
setpoint, gain 1 moves the target onto the goal in one step when it is within
1 cm and the hand settles within about 5 mm (gravity sag of the weld).

Gripper, two mappings of the target openness to Meta-World's command:

- ``"threshold"`` (for targets that are *measured* openness, the claw gap):
  ``-1`` (open) when the target openness is at least ``open_threshold``,
  else ``+1`` (close). The threshold sits between the openness of a closed
  grasp (0.2-0.5 on the medium tasks' objects) and of an open hand (1.0), so
  a grasp is held while the fingers rest on an object and a slightly noisy
  "open" prediction still opens.
- ``"linear"`` (for *commanded* targets, :func:`openness_from_gripper_command`):
  the inverse of ``openness = (1 - g) / 2``, so a commanded effort (several
  experts grasp at partial effort) is reproduced exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from patchalign.envs.metaworld.env import ACTION_SCALE

# Meta-World's gripper commands (4th action component).
GRIPPER_CLOSE = 1.0
GRIPPER_OPEN = -1.0


def gripper_command(openness: float, *, open_threshold: float = 0.75) -> float:
    """Meta-World's gripper action for a target openness.

    Args:
        openness: target openness (1 = fully open, 0 = closed); values a
            little outside [0, 1] (noisy predictions) are accepted.
        open_threshold: openness at and above which the gripper opens.

    Returns:
        ``-1.0`` (open) if ``openness >= open_threshold`` else ``+1.0`` (close).
    """
    value = float(openness)
    if not np.isfinite(value):
        raise ValueError(f"target openness must be finite, got {openness}")
    return GRIPPER_OPEN if value >= open_threshold else GRIPPER_CLOSE


def openness_from_gripper_command(command: float) -> float:
    """The openness a commanded gripper effort stands for: ``(1 - g) / 2`` of ``g`` clipped to
    [-1, 1] (``-1`` open -> 1, ``+1`` closed -> 0)."""
    return (1.0 - float(np.clip(command, -1.0, 1.0))) / 2.0


GRIPPER_MAPPINGS = ("threshold", "linear")


@dataclass(frozen=True)
class PositionController:
    """Proportional position control with clipped steps (see the module docstring).

    Attributes:
        gain: fraction of the remaining distance covered per step (1 = jump
            the setpoint onto the target when within one maximal step).
        max_action: per-axis limit of the xyz action, in Meta-World units
            (1 = 0.01 m per step); at most 1.
        open_threshold: openness at and above which the gripper opens
            (``gripper="threshold"``).
        gripper: ``"threshold"`` or ``"linear"`` (module docstring).
    """

    gain: float = 1.0
    max_action: float = 1.0
    open_threshold: float = 0.75
    gripper: str = "threshold"

    def __post_init__(self) -> None:
        if not (np.isfinite(self.gain) and self.gain > 0):
            raise ValueError(f"gain must be a positive number, got {self.gain}")
        if not 0 < self.max_action <= 1:
            raise ValueError(f"max_action must be in (0, 1] (Meta-World clips actions to [-1, 1]), got {self.max_action}")
        if not 0 < self.open_threshold <= 1:
            raise ValueError(f"open_threshold must be in (0, 1], got {self.open_threshold}")
        if self.gripper not in GRIPPER_MAPPINGS:
            raise ValueError(f"gripper must be one of {GRIPPER_MAPPINGS}, got {self.gripper!r}")

    def __call__(self, reference_xyz: np.ndarray, target_xyz: np.ndarray, target_openness: float) -> np.ndarray:
        """The action that moves the tool-centre point towards a target.

        Args:
            reference_xyz: ``(3,)`` current TCP setpoint in metres (world);
                ``MetaWorldEnv.tcp_setpoint``.
            target_xyz: ``(3,)`` target TCP position in metres (world).
            target_openness: target gripper openness in [0, 1].

        Returns:
            ``(4,)`` float32 action: xyz in [-max_action, max_action] (units of
            0.01 m), gripper command in [-1, 1] (-1 open, +1 close).
        """
        reference = _as_point(reference_xyz, "reference_xyz")
        target = _as_point(target_xyz, "target_xyz")
        delta = np.clip(self.gain * (target - reference) / ACTION_SCALE, -self.max_action, self.max_action)
        if self.gripper == "linear":
            value = float(target_openness)
            if not np.isfinite(value):
                raise ValueError(f"target openness must be finite, got {target_openness}")
            grip = float(np.clip(1.0 - 2.0 * value, -1.0, 1.0))
        else:
            grip = gripper_command(target_openness, open_threshold=self.open_threshold)
        return np.array([*delta, grip], dtype=np.float32)


def _as_point(value: np.ndarray, name: str) -> np.ndarray:
    point = np.asarray(value, dtype=np.float64)
    if point.shape != (3,):
        raise ValueError(f"{name} must be a (3,) position in metres, got shape {point.shape}")
    if not np.isfinite(point).all():
        raise ValueError(f"{name} has non-finite values: {point}")
    return point


def controller_for_target(trajectory_target: str) -> PositionController:
    """The controller that executes a policy trained on ``trajectory_target`` (the sampler's
    rule): commanded targets carry the gripper effort linearly, measured ones the claw gap."""
    if trajectory_target == "commanded":
        return PositionController(gripper="linear")
    if trajectory_target == "measured":
        return PositionController(gripper="threshold")
    raise ValueError(f"unknown trajectory target {trajectory_target!r}; expected 'measured' or 'commanded'")
