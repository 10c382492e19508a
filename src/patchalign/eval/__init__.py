"""Evaluation: benchmark adapters and the shared report (method spec §7).

* :mod:`.report` - ``write_report(results, out_dir, title=...)``: the JSON,
  markdown table and bar chart every benchmark's evaluation writes.
* :mod:`.rlbench` - keypose evaluation in RLBench (CoppeliaSim), 25 episodes
  per task, up to 20 keyposes, motion planning between them.
* :mod:`.calvin` - trajectory evaluation in CALVIN (PyBullet), 25 trials per
  task, up to 360 steps.

Both adapters take the simulator as an injected ``env_factory`` (the real one
imports ``rlbench`` / ``calvin_env`` only when called), so their episode loops
are tested here with small fakes of the same interface. What they share lives
in this file: the predictor contract and the gripper-history buffer.

A *predictor* is any callable ``batch -> (B, L, 8)`` tensor taking the
canonical batch of ``docs/contracts.md`` (B = 1 here) and returning absolute
world poses ``xyz, quaternion xyzw, openness``; e.g.
``lambda b: policy.predict_action(b)``. If it has a ``reset()`` method, the
adapters call it at the start of every episode.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

Predictor = Callable[[dict[str, Any]], Any]

__all__ = ["PoseHistory", "Predictor", "checked_prediction", "reset_predictor"]


class PoseHistory:
    """The last ``nhist`` end-effector states, oldest first (3DDA pads with the first)."""

    def __init__(self, nhist: int, first_pose: np.ndarray) -> None:
        if nhist < 1:
            raise ValueError(f"nhist must be >= 1, got {nhist}")
        pose = np.asarray(first_pose, dtype=np.float32).reshape(8)
        self._poses: deque[np.ndarray] = deque([pose] * nhist, maxlen=nhist)

    def push(self, pose: np.ndarray) -> None:
        """Append the newest state (8,)."""
        self._poses.append(np.asarray(pose, dtype=np.float32).reshape(8))

    def array(self) -> np.ndarray:
        """``(nhist, 8)`` float32, oldest first, current last."""
        return np.stack(self._poses)


def reset_predictor(predictor: Predictor) -> None:
    """Call ``predictor.reset()`` when it has one."""
    reset = getattr(predictor, "reset", None)
    if callable(reset):
        reset()


def checked_prediction(predictor: Predictor, batch: dict[str, Any], *, horizon: int | None = None) -> np.ndarray:
    """Run the predictor on a one-sample batch and validate its answer.

    Args:
        predictor: ``batch -> (1, L, 8)``.
        batch: the canonical batch (B = 1).
        horizon: the required L, or ``None`` for any L >= 1.

    Returns:
        ``(L, 8)`` float64 poses with unit xyzw quaternions (renormalised;
        norms off by more than 1e-2 are refused) and openness in [0, 1].

    Raises:
        ValueError: wrong shape, NaN/inf, a non-unit quaternion or openness
            outside [0, 1].
    """
    out = predictor(batch)
    if hasattr(out, "detach"):
        out = out.detach().float().cpu().numpy()
    arr = np.asarray(out, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[0] != 1 or arr.shape[2] != 8 or arr.shape[1] < 1:
        raise ValueError(f"predictor must return (1, L, 8) poses [xyz, quaternion xyzw, openness], got shape {arr.shape}")
    if horizon is not None and arr.shape[1] != horizon:
        raise ValueError(f"predictor returned L={arr.shape[1]} poses, expected {horizon}")
    poses = arr[0]
    if not np.isfinite(poses).all():
        raise ValueError("predictor returned NaN or inf")
    norms = np.linalg.norm(poses[:, 3:7], axis=1)
    if (np.abs(norms - 1.0) > 1e-2).any():
        raise ValueError(f"predictor returned non-unit quaternions (norms {norms.round(4).tolist()}); expected xyzw unit quaternions")
    if (poses[:, 7] < 0).any() or (poses[:, 7] > 1).any():
        raise ValueError(f"predictor openness must be in [0, 1], got {poses[:, 7].tolist()}")
    poses = poses.copy()
    poses[:, 3:7] /= norms[:, None]
    return poses
