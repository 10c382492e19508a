"""One demonstration as numpy arrays: the unit that every data reader produces.

Every benchmark reader (RLBench, CALVIN, Meta-World, the synthetic scenes)
converts its own format into an :class:`Episode`, and the
:class:`~patchalign.data.store.EpisodeStore` writes and reads exactly this
structure. Nothing downstream of the store knows which benchmark an episode
came from. The field layout is fixed by ``docs/contracts.md`` ("Episode
store"); :meth:`Episode.validate` is where that contract is enforced, so a
reader that gets a quaternion order, a dtype or a camera count wrong fails at
write time with the field named, not weeks later as a bad success rate.

Poses are 8-vectors ``xyz (m), quaternion xyzw, gripper openness in [0, 1]``
in the world frame. Cameras follow the OpenCV convention (x right, y down,
z forward); ``extrinsics`` are camera-to-world.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from patchalign.geometry import check_unit_quaternion, depth_to_world

# Width of one end-effector state / action: xyz, quaternion xyzw, openness.
POSE_DIM = 8
# The ``meta`` key of the support surface's world height (m), recorded by a collector whose
# benchmark knows it (Meta-World: the task's table top plus a clearance). The sampler hands it
# to the policy as ``region_floor``: the table cut of its point branch for that episode.
REGION_FLOOR_KEY = "region_floor_z"
# Tolerance on |q| - 1 for stored quaternions (float32 round-off is ~1e-7;
# readers converting from Euler angles stay well inside this).
QUATERNION_ATOL = 1e-3


@dataclass
class Episode:
    """One demonstration (T frames, ncam cameras of H x W pixels).

    Attributes:
        rgb: ``(T, ncam, 3, H, W)`` uint8 camera images.
        pcd: ``(T, ncam, 3, H, W)`` float32 world xyz in metres per pixel,
            NaN = invalid; may be ``None`` when ``depth``, ``intrinsics`` and
            ``extrinsics`` are given (see :meth:`pcd_from_depth`).
        proprio: ``(T, 8)`` float32 end-effector state at each frame.
        action: ``(T, 8)`` float32 pose target commanded at frame t: in
            keyframe-only stores the next keyframe's pose, in dense stores the
            next frame's pose.
        instruction: the language instruction.
        task: task name.
        cameras: ``ncam`` camera names, in the order of the camera axis.
        seed: the seed the episode was generated / collected with.
        keyframes: ``(K,)`` int64 sorted frame indices, or ``None`` when
            every stored frame is a keyframe (keyframe-only store).
        intrinsics: ``(ncam, 3, 3)`` pinhole matrices in pixels, or ``None``.
        extrinsics: ``(T, ncam, 4, 4)`` camera-to-world matrices, or ``None``.
        depth: ``(T, ncam, H, W)`` metric depth along the optical axis (m),
            ``<= 0``/NaN = invalid, or ``None``.
        env_action: ``(T, A)`` the benchmark's native action, or ``None``.
        meta: free JSON-serialisable metadata.
    """

    rgb: np.ndarray
    pcd: np.ndarray | None
    proprio: np.ndarray
    action: np.ndarray
    instruction: str
    task: str
    cameras: list[str]
    seed: int
    keyframes: np.ndarray | None = None
    intrinsics: np.ndarray | None = None
    extrinsics: np.ndarray | None = None
    depth: np.ndarray | None = None
    env_action: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    # ------------------------------------------------------------------ sizes
    @property
    def num_frames(self) -> int:
        """T, the number of stored frames."""
        return int(self.rgb.shape[0])

    @property
    def num_cameras(self) -> int:
        """ncam, the number of cameras."""
        return int(self.rgb.shape[1])

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W) of the images in pixels."""
        return int(self.rgb.shape[3]), int(self.rgb.shape[4])

    # ------------------------------------------------------------- geometry
    def pcd_from_depth(self) -> np.ndarray:
        """Back-project ``depth`` to a world point cloud.

        Returns:
            ``(T, ncam, 3, H, W)`` float32 world xyz (m); NaN where the depth
            is invalid (<= 0, NaN or inf).

        Raises:
            ValueError: if ``depth``, ``intrinsics`` or ``extrinsics`` is missing.
        """
        missing = [n for n in ("depth", "intrinsics", "extrinsics") if getattr(self, n) is None]
        if missing:
            raise ValueError(
                f"Episode.pcd_from_depth needs depth, intrinsics and extrinsics; missing: {missing}"
            )
        return pcd_from_depth(self.depth, self.intrinsics, self.extrinsics)

    def ensure_pcd(self) -> "Episode":
        """Fill ``pcd`` from depth when it is absent; returns ``self``."""
        if self.pcd is None:
            self.pcd = self.pcd_from_depth()
        return self

    def replace(self, **changes: Any) -> "Episode":
        """A shallow copy with some fields replaced (arrays are shared)."""
        return dataclasses.replace(self, **changes)

    # ------------------------------------------------------------ validation
    def validate(self) -> "Episode":
        """Check every field against the contract; returns ``self``.

        Raises:
            ValueError: naming the first field that is wrong and what was
                expected of it.
        """
        t, ncam, h, w = _validate_images(self)
        _validate_pose_array(self.proprio, "proprio", t)
        _validate_pose_array(self.action, "action", t)
        _validate_strings(self, ncam)
        _validate_keyframes(self.keyframes, t)
        _validate_cameras(self, t, ncam, h, w)
        if self.env_action is not None:
            arr = _require_array(self.env_action, "env_action")
            if arr.ndim != 2 or arr.shape[0] != t:
                raise ValueError(f"Episode.env_action: expected shape (T={t}, A), got {arr.shape}")
            if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
                raise ValueError(f"Episode.env_action: expected a numeric dtype, got {arr.dtype}")
        _validate_meta(self.meta)
        return self


def pcd_from_depth(depth: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray) -> np.ndarray:
    """Back-project depth images of ncam cameras over F frames.

    Args:
        depth: ``(F, ncam, H, W)`` metric depth (m).
        intrinsics: ``(ncam, 3, 3)`` pinhole matrices (pixels).
        extrinsics: ``(F, ncam, 4, 4)`` camera-to-world matrices.

    Returns:
        ``(F, ncam, 3, H, W)`` float32 world xyz (m), NaN where depth is invalid.
    """
    # float64 for the back-projection: far points lose mm in float32 matmuls.
    depth_t = torch.from_numpy(np.asarray(depth, dtype=np.float64))
    intr = torch.from_numpy(np.asarray(intrinsics, dtype=np.float64))
    extr = torch.from_numpy(np.asarray(extrinsics, dtype=np.float64))
    intr = intr.expand(depth_t.shape[0], *intr.shape)
    xyz = depth_to_world(depth_t, intr, extr)
    return xyz.to(torch.float32).numpy()


# ---------------------------------------------------------------- validators
def _require_array(value: Any, name: str) -> np.ndarray:
    if not isinstance(value, np.ndarray):
        raise ValueError(f"Episode.{name}: expected a numpy array, got {type(value).__name__}")
    return value


def _check_dtype(arr: np.ndarray, name: str, dtype: type) -> None:
    if arr.dtype != dtype:
        raise ValueError(f"Episode.{name}: expected dtype {np.dtype(dtype)}, got {arr.dtype}")


def _validate_images(ep: Episode) -> tuple[int, int, int, int]:
    """Check rgb / pcd / depth shapes; return (T, ncam, H, W)."""
    rgb = _require_array(ep.rgb, "rgb")
    if rgb.ndim != 5 or rgb.shape[2] != 3:
        raise ValueError(f"Episode.rgb: expected shape (T, ncam, 3, H, W), got {rgb.shape}")
    _check_dtype(rgb, "rgb", np.uint8)
    t, ncam, _, h, w = rgb.shape
    if t < 1 or ncam < 1 or h < 1 or w < 1:
        raise ValueError(f"Episode.rgb: expected non-empty (T, ncam, 3, H, W), got {rgb.shape}")
    if ep.pcd is not None:
        pcd = _require_array(ep.pcd, "pcd")
        if pcd.shape != rgb.shape:
            raise ValueError(
                f"Episode.pcd: expected shape (T, ncam, 3, H, W) = {rgb.shape} like rgb, got {pcd.shape}"
            )
        _check_dtype(pcd, "pcd", np.float32)
    if ep.depth is not None:
        depth = _require_array(ep.depth, "depth")
        if depth.shape != (t, ncam, h, w):
            raise ValueError(f"Episode.depth: expected shape (T, ncam, H, W) = {(t, ncam, h, w)}, got {depth.shape}")
        if not np.issubdtype(depth.dtype, np.floating):
            raise ValueError(f"Episode.depth: expected a float dtype (metres), got {depth.dtype}")
    if ep.pcd is None and (ep.depth is None or ep.intrinsics is None or ep.extrinsics is None):
        raise ValueError(
            "Episode.pcd: is None, so depth, intrinsics and extrinsics are all required to compute it"
        )
    return t, ncam, h, w


def _validate_pose_array(arr: Any, name: str, t: int) -> None:
    arr = _require_array(arr, name)
    if arr.shape != (t, POSE_DIM):
        raise ValueError(f"Episode.{name}: expected shape (T={t}, 8) [xyz, quat xyzw, openness], got {arr.shape}")
    _check_dtype(arr, name, np.float32)
    if not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"Episode.{name}: non-finite value at frame {bad[0]}, column {bad[1]}")
    check_unit_quaternion(torch.from_numpy(arr[:, 3:7]), atol=QUATERNION_ATOL, name=f"Episode.{name}[:, 3:7] (xyzw)")
    openness = arr[:, 7]
    if (openness < 0).any() or (openness > 1).any():
        bad = int(np.argmax((openness < 0) | (openness > 1)))
        raise ValueError(
            f"Episode.{name}[:, 7] (gripper openness): expected values in [0, 1], got {openness[bad]} at frame {bad}"
        )


def _validate_strings(ep: Episode, ncam: int) -> None:
    if not isinstance(ep.instruction, str):
        raise ValueError(f"Episode.instruction: expected str, got {type(ep.instruction).__name__}")
    if not isinstance(ep.task, str) or not ep.task:
        raise ValueError(f"Episode.task: expected a non-empty str, got {ep.task!r}")
    if isinstance(ep.seed, (bool, np.bool_)) or not isinstance(ep.seed, (int, np.integer)):
        raise ValueError(f"Episode.seed: expected int, got {type(ep.seed).__name__}")
    cams = ep.cameras
    if not isinstance(cams, (list, tuple)) or not all(isinstance(c, str) and c for c in cams):
        raise ValueError(f"Episode.cameras: expected a list of non-empty str, got {cams!r}")
    if len(cams) != ncam:
        raise ValueError(f"Episode.cameras: expected {ncam} names (ncam of rgb), got {len(cams)}: {list(cams)}")
    if len(set(cams)) != len(cams):
        raise ValueError(f"Episode.cameras: names must be unique, got {list(cams)}")


def _validate_keyframes(keyframes: Any, t: int) -> None:
    if keyframes is None:
        return
    kf = _require_array(keyframes, "keyframes")
    if kf.ndim != 1:
        raise ValueError(f"Episode.keyframes: expected shape (K,), got {kf.shape}")
    _check_dtype(kf, "keyframes", np.int64)
    if kf.size and (kf.min() < 0 or kf.max() >= t):
        raise ValueError(f"Episode.keyframes: expected frame indices in [0, {t}), got {kf.tolist()}")
    if (np.diff(kf) <= 0).any():
        raise ValueError(f"Episode.keyframes: expected strictly increasing indices, got {kf.tolist()}")


def _validate_cameras(ep: Episode, t: int, ncam: int, h: int, w: int) -> None:
    if ep.intrinsics is not None:
        intr = _require_array(ep.intrinsics, "intrinsics")
        if intr.shape != (ncam, 3, 3):
            raise ValueError(f"Episode.intrinsics: expected shape (ncam={ncam}, 3, 3), got {intr.shape}")
        if not np.issubdtype(intr.dtype, np.floating) or not np.isfinite(intr).all():
            raise ValueError("Episode.intrinsics: expected finite float values")
        zeros = intr[:, [0, 1, 2, 2], [1, 0, 0, 1]]
        positive_focal = (intr[:, 0, 0] > 0).all() and (intr[:, 1, 1] > 0).all()
        if not np.allclose(zeros, 0.0) or not np.allclose(intr[:, 2, 2], 1.0) or not positive_focal:
            raise ValueError(
                "Episode.intrinsics: expected pinhole matrices [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0"
            )
    if ep.extrinsics is not None:
        extr = _require_array(ep.extrinsics, "extrinsics")
        if extr.shape != (t, ncam, 4, 4):
            raise ValueError(f"Episode.extrinsics: expected shape (T={t}, ncam={ncam}, 4, 4), got {extr.shape}")
        if not np.issubdtype(extr.dtype, np.floating) or not np.isfinite(extr).all():
            raise ValueError("Episode.extrinsics: expected finite float values")
        if not np.allclose(extr[..., 3, :], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
            raise ValueError("Episode.extrinsics: expected homogeneous 4x4 matrices with last row [0, 0, 0, 1]")
        rot = extr[..., :3, :3].astype(np.float64)
        eye = np.eye(3)
        if not np.allclose(rot @ np.swapaxes(rot, -1, -2), eye, atol=1e-3) or (np.linalg.det(rot) <= 0).any():
            raise ValueError(
                "Episode.extrinsics: rotation block is not a rotation "
                "(expected orthonormal, det +1: rigid camera-to-world transforms)"
            )


def _validate_meta(meta: Any) -> None:
    if not isinstance(meta, dict):
        raise ValueError(f"Episode.meta: expected a dict, got {type(meta).__name__}")
    try:
        json.dumps(meta, allow_nan=False)
    except (TypeError, ValueError) as err:
        raise ValueError(f"Episode.meta: must be JSON-serialisable ({err})") from err
