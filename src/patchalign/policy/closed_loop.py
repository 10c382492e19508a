"""The policy's closed-loop face: observation -> batch, the gripper history, the action queue.

Every benchmark (Meta-World, RLBench, CALVIN) and a real robot drive a policy the same way::

    policy.reset()                        # a new episode: empty history and queue
    while not done:
        pose = policy.select_action(obs)  # (8,) xyz, quaternion xyzw, openness
        obs = robot_or_sim.execute(pose)

:class:`ClosedLoop` implements this for any *predictor* (a callable ``batch -> (1, L, 8)``
absolute poses, e.g. ``PatchAlignPolicy.predict_action``, a checkpoint, the Meta-World
oracle): it keeps the last ``nhist`` gripper states, asks the predictor for a plan whenever its
queue is empty, and hands out the plan's first ``replan_every`` poses one per call (receding
horizon). ``PatchAlignPolicy.reset`` / ``select_action`` are this class around the policy's
own ``predict_action``.

An :class:`Observation` is the benchmark-neutral input of one step, in the layout of
docs/contracts.md; :func:`observation_batch` is the one conversion into the canonical batch.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

Predictor = Callable[[dict[str, Any]], Any]
# The batch key of the per-sample sampling generators a ClosedLoop with a sampling seed adds (a
# list of torch.Generator, one per sample): predictors that sample draw each sample's noise there.
SAMPLING_GENERATORS = "sampling_generators"

__all__ = ["ClosedLoop", "Observation", "PoseHistory", "Predictor", "checked_prediction", "checked_predictions",
           "concat_batches", "observation_batch", "reset_predictor"]


@dataclass(frozen=True)
class Observation:
    """One step's input to a closed-loop policy.

    Attributes:
        pose: ``(8,)`` current gripper state: xyz (m, world), quaternion xyzw, openness.
        instruction: the episode's language instruction.
        task: the task name (logged in the batch, not used by the model).
        rgb: ``(ncam, 3, H, W)`` uint8, or float in [0, 1]; ``None`` on steps whose images
            were not rendered (allowed only while the policy's queue is not empty).
        pcd: ``(ncam, 3, H, W)`` world xyz per pixel (m), the same cameras; ``None`` with ``rgb``.
        region_floor: world height (m) of the support surface the scene stands on, where the
            benchmark knows it (Meta-World: the task's table top plus a clearance); policies
            with ``region_floor_from_observation`` leave the points at or below it out of their
            point branch. ``None``: not given (the policy's ``region_min_z`` applies).
    """

    pose: np.ndarray
    instruction: str
    task: str
    rgb: Any = None
    pcd: Any = None
    region_floor: float | None = None

    @property
    def has_images(self) -> bool:
        return self.rgb is not None and self.pcd is not None


class PoseHistory:
    """The last ``nhist`` end-effector states, oldest first; padded with the first (as 3DDA and
    the training sampler's ``history_window`` do)."""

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


def observation_batch(obs: Observation, history: np.ndarray, *, device: str = "cpu",
                      image_size: tuple[int, int] | None = None) -> dict[str, Any]:
    """The canonical one-sample batch (docs/contracts.md) of an observation.

    Args:
        obs: an observation with images.
        history: ``(nhist, 8)`` gripper states, current last.
        device: torch device of the tensors.
        image_size: ``(H, W)`` to resize images and point maps to (nearest point, as the
            sampler does); ``None`` keeps them.

    Returns:
        ``{"rgb": (1, ncam, 3, H, W) float32 in [0, 1], "pcd": (1, ncam, 3, H, W) float32,
        "instruction": [str], "gripper_history": (1, nhist, 8), "task": [str],
        "region_floor": (1,) float32}`` (NaN where the observation gives no floor).
    """
    import torch

    if not obs.has_images:
        raise ValueError("this observation has no rgb/pcd, but the policy needs images to plan")
    rgb, pcd = np.asarray(obs.rgb), np.asarray(obs.pcd, dtype=np.float32)
    if rgb.ndim != 4 or rgb.shape[1] != 3 or pcd.shape != rgb.shape:
        raise ValueError(f"observation: expected rgb and pcd of shape (ncam, 3, H, W), got {rgb.shape} and {pcd.shape}")
    scale = 255.0 if rgb.dtype == np.uint8 else 1.0
    rgb_t = (torch.from_numpy(rgb.astype(np.float32)) / scale).clamp(0.0, 1.0)[None]
    pcd_t = torch.from_numpy(np.ascontiguousarray(pcd))[None]
    if image_size is not None and tuple(rgb_t.shape[-2:]) != tuple(image_size):
        from patchalign.data.sampler import resize_images

        rgb_t, pcd_t = resize_images(rgb_t, pcd_t, tuple(image_size))
    history = np.asarray(history, dtype=np.float32)
    if history.ndim != 2 or history.shape[1] != 8:
        raise ValueError(f"gripper history must be (nhist, 8), got {history.shape}")
    return {
        "rgb": rgb_t.to(device),
        "pcd": pcd_t.to(device),
        "instruction": [obs.instruction],
        "gripper_history": torch.from_numpy(history).to(device)[None],
        "task": [obs.task],
        "region_floor": torch.tensor([np.nan if obs.region_floor is None else float(obs.region_floor)],
                                     dtype=torch.float32, device=device),
    }


def concat_batches(batches: list[dict[str, Any]]) -> dict[str, Any]:
    """One batch of several :func:`observation_batch` results: tensors concatenated along B, lists
    joined. The observations must share their camera count and image size."""
    import torch

    out: dict[str, Any] = {}
    for key in batches[0]:
        values = [b[key] for b in batches]
        out[key] = torch.cat(values) if isinstance(values[0], torch.Tensor) else [v for b in values for v in b]
    return out


def reset_predictor(predictor: Any) -> None:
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
    return checked_predictions(predictor, batch, 1, horizon=horizon)[0]


def checked_predictions(predictor: Predictor, batch: dict[str, Any], count: int, *,
                        horizon: int | None = None) -> list[np.ndarray]:
    """:func:`checked_prediction` for a batch of ``count`` samples: ``count`` ``(L, 8)`` plans."""
    out = predictor(batch)
    if hasattr(out, "detach"):
        out = out.detach().float().cpu().numpy()
    arr = np.asarray(out, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[0] != count or arr.shape[2] != 8 or arr.shape[1] < 1:
        raise ValueError(f"predictor must return ({count}, L, 8) poses [xyz, quaternion xyzw, openness], "
                         f"got shape {arr.shape}")
    if horizon is not None and arr.shape[1] != horizon:
        raise ValueError(f"predictor returned L={arr.shape[1]} poses, expected {horizon}")
    return [_valid_plan(poses) for poses in arr]


def _valid_plan(poses: np.ndarray) -> np.ndarray:
    """``(L, 8)`` poses checked and with renormalised quaternions (see :func:`checked_prediction`)."""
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


class ClosedLoop:
    """Receding-horizon execution of a predictor: history, planning and an action queue.

    Args:
        predictor: ``batch -> (1, L, 8)`` absolute poses; its ``reset()`` (if any) is called
            by :meth:`reset`.
        nhist: gripper states in the batch's ``gripper_history``.
        horizon: the L the predictor must return, or ``None`` for any.
        replan_every: poses of each plan executed before the next plan (``None``: all of them).
        steps_per_waypoint: calls of :meth:`select_action` that return each planned pose
            (a position controller tracking each waypoint for several env steps).
        device: torch device of the batch.
        image_size: resize observations to this ``(H, W)`` (``None``: as given).
    """

    def __init__(self, predictor: Predictor, *, nhist: int, horizon: int | None = None,
                 replan_every: int | None = None, steps_per_waypoint: int = 1, device: str = "cpu",
                 image_size: tuple[int, int] | None = None) -> None:
        for name, value in (("nhist", nhist), ("steps_per_waypoint", steps_per_waypoint)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"ClosedLoop.{name} must be a positive int, got {value!r}")
        for name, value in (("horizon", horizon), ("replan_every", replan_every)):
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
                raise ValueError(f"ClosedLoop.{name} must be a positive int or None, got {value!r}")
        if horizon is not None and replan_every is not None and replan_every > horizon * steps_per_waypoint:
            raise ValueError(f"ClosedLoop.replan_every={replan_every} exceeds the plan's length "
                             f"horizon * steps_per_waypoint = {horizon * steps_per_waypoint} steps")
        self.predictor = predictor
        self.nhist, self.horizon = nhist, horizon
        self.replan_every, self.steps_per_waypoint = replan_every, steps_per_waypoint
        self.device, self.image_size = device, image_size
        self._history: PoseHistory | None = None
        self._queue: deque[np.ndarray] = deque()
        self.predictions = 0
        self.last_plan: np.ndarray | None = None
        self._generator: Any = None

    def reset(self, *, sampling_seed: int | None = None) -> None:
        """Forget the episode: the history, the queued poses, the prediction count.

        ``sampling_seed``: give the episode its own sampling generator (in every batch it plans
        from, :data:`SAMPLING_GENERATORS`), so its plans are a function of its seed and its own
        observations, not of the episodes planned before or beside it. ``None``: the predictor's
        own randomness.
        """
        reset_predictor(self.predictor)
        self._history = None
        self._queue.clear()
        self.predictions = 0
        self.last_plan = None
        self._generator = None
        if sampling_seed is not None:
            import torch

            self._generator = torch.Generator(device=self.device).manual_seed(int(sampling_seed))

    @property
    def needs_images(self) -> bool:
        """Whether the next :meth:`select_action` plans (and so needs the observation's images)."""
        return not self._queue

    def history(self) -> np.ndarray:
        """``(nhist, 8)`` the states seen so far (current last)."""
        if self._history is None:
            raise RuntimeError("no observation yet: call select_action first")
        return self._history.array()

    def select_action(self, obs: Observation) -> np.ndarray:
        """The pose to execute now, ``(8,)`` float64: from the queue, or from a new plan.

        Every call records ``obs.pose`` in the history, so call it once per executed step.
        """
        batch = self.observe(obs)
        if batch is not None:
            self.accept_plan(checked_prediction(self.predictor, batch, horizon=self.horizon))
        return self.next_pose()

    # The three parts of select_action, for a runner that plans many episodes in one predictor
    # call (envs.runner.run_closed_loop_batch): observe each, predict the batch, accept each plan.
    def observe(self, obs: Observation) -> dict[str, Any] | None:
        """Record ``obs.pose``; the one-sample batch to plan from when the queue is empty, else None."""
        if self._history is None:
            self._history = PoseHistory(self.nhist, obs.pose)
        else:
            self._history.push(obs.pose)
        if self._queue:
            return None
        batch = observation_batch(obs, self._history.array(), device=self.device, image_size=self.image_size)
        if self._generator is not None:
            batch[SAMPLING_GENERATORS] = [self._generator]
        return batch

    def accept_plan(self, plan: np.ndarray) -> None:
        """Queue a checked ``(L, 8)`` plan (from :func:`checked_prediction(s) <checked_predictions>`)."""
        if self._queue:
            raise RuntimeError("a plan was accepted while the previous one still has poses queued")
        if self.horizon is not None and len(plan) != self.horizon:
            raise ValueError(f"a plan of {len(plan)} poses, expected {self.horizon}")
        self.predictions += 1
        self.last_plan = plan
        count = self.replan_every or len(plan) * self.steps_per_waypoint
        count = min(count, len(plan) * self.steps_per_waypoint)
        self._queue.extend(plan[i // self.steps_per_waypoint] for i in range(count))

    def next_pose(self) -> np.ndarray:
        """The next queued pose ``(8,)`` (after :meth:`observe` and, if it asked, :meth:`accept_plan`)."""
        if not self._queue:
            raise RuntimeError("no pose queued: observe() asked for a plan that was not accepted")
        return self._queue.popleft().copy()
