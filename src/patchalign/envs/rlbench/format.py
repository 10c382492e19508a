"""RLBench's data formats and conventions (method spec §5 and §7): what the converters share.

The readers: :mod:`.packaged` (3DDA's ``.dat`` files), :mod:`.raw` (raw RLBench demos) and
:mod:`.instructions` (the instruction files of both).

Two sources are read (layouts in ``shared/spec/formats.md``):

1. **3D Diffuser Actor's packaged demos** ("Peract_packaged"):
   ``ROOT/{train,val}/{task}+{variation}/ep{N}.dat``, each a blosc-compressed
   pickle of a 6-element list for one demo of K keyframes::

       0  frame ids, range(K)
       1  (K, ncam, 2, 3, H, W): per camera [0] RGB in [-1, 1], [1] world XYZ
       2  K x (1, 8): the next keyframe's action
       3  K+1 dicts {camera: (u, v)} (only the key order = camera order is used)
       4  K x (1, 8): the current gripper state
       5  K x (N_i, 8): dense poses from this keyframe to the next

   3DDA writes element 1 with ``torch.Tensor.numpy()``; either a numpy array
   or a tensor is accepted everywhere.

2. **Raw RLBench demos** (``episodeN/low_dim_obs.pkl``, ``{cam}_rgb/{i}.png``,
   ``{cam}_depth/{i}.png``, ``variation_descriptions.pkl``), cut into
   keyframes with :func:`~patchalign.envs.keyframes.discover_keyframes`.

Both produce the same :class:`~patchalign.data.Episode`: T = K frames, frame
t observes the scene at the t-th observation frame (frame 0, then every
keyframe but the last), ``proprio[t]`` is the gripper state there and
``action[t]`` the pose at the next keyframe; every frame is a keyframe.

Facts of RLBench this module relies on (checked against RLBench / PyRep
source through the project's code search, restated in our words):

* Poses are ``x, y, z, qx, qy, qz, qw`` (PyRep's quaternion order is xyzw)
  followed by ``gripper_open`` in {0, 1}.
* Depth PNGs pack a 24-bit integer into R (high byte), G, B (low byte); the
  integer over ``2**24 - 1`` is the depth normalised between the camera's
  near and far planes, so metres = near + value * (far - near). The planes
  are stored per frame in ``obs.misc['{cam}_camera_near' / '_far']``.
* ``obs.misc['{cam}_camera_extrinsics']`` is the camera pose in the world
  (camera-to-world), and ``'{cam}_camera_intrinsics'`` is PyRep's matrix
  whose focal lengths are *negative* (-W / (2 tan(fov/2))): RLBench's camera
  frame has x and y opposite to OpenCV's. RLBench back-projects pixel
  (column u, row v) at depth d to ``R K^-1 [u d, v d, d] + C`` with pixel
  indices (no half-pixel offset). :func:`rlbench_camera_to_opencv` turns both
  matrices into the OpenCV convention of ``docs/contracts.md`` so that our
  back-projection reproduces RLBench's point cloud.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from patchalign.errors import InvalidInputError


logger = logging.getLogger(__name__)

# Camera order of 3DDA's packaged data (its packaging script's default).
PACKAGED_CAMERAS: tuple[str, ...] = ("left_shoulder", "right_shoulder", "wrist", "front")
# RLBench (PyRep) stores quaternions as x, y, z, w.
RLBENCH_QUATERNION_ORDER = "xyzw"
# RLBench's fixed-point scale of depth PNGs: 24 bits.
RLBENCH_DEPTH_SCALE = 2**24 - 1
_QUATERNION_ORDERS = ("xyzw", "wxyz")
# Where converters put side arrays the episode meta points to (relative to the store root).
INSTRUCTION_FEATURES_DIR = Path("meta") / "instruction_features"


# ===================================================================== poses
def poses_to_xyzw(poses: np.ndarray, *, order: str, name: str) -> np.ndarray:
    """Validate 8-vector poses and return them with an xyzw quaternion.

    Args:
        poses: ``(N, 8)`` x, y, z (m), a quaternion in ``order``, openness.
        order: the quaternion order of ``poses``: ``"xyzw"`` (RLBench's) or
            ``"wxyz"``; anything else is refused rather than guessed.
        name: what the poses are (a file and field), for error messages.

    Returns:
        ``(N, 8)`` float32 x, y, z, qx, qy, qz, qw, openness.

    Raises:
        ValueError: unknown order, wrong shape, non-finite values or a
            quaternion whose norm is not 1 (within 1e-3).
    """
    if order not in _QUATERNION_ORDERS:
        raise ValueError(
            f"{name}: quaternion order {order!r} is ambiguous or unknown; pass order='xyzw' (RLBench's) or 'wxyz' explicitly"
        )
    import torch

    from patchalign.geometry import check_unit_quaternion, reorder_quaternion

    arr = np.asarray(poses, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 8:
        raise ValueError(f"{name}: expected poses of shape (N, 8) [xyz, quaternion, openness], got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: poses contain NaN or inf")
    quat = torch.from_numpy(arr[:, 3:7])
    try:
        check_unit_quaternion(quat, atol=1e-3, name=f"{name} quaternion ({order})")
    except ValueError as err:
        raise InvalidInputError(f"{err}; the data are not poses of this layout or the quaternion order is "
                                "wrong") from None
    quat = reorder_quaternion(quat, src=order, dst="xyzw").numpy()
    out = np.concatenate([arr[:, :3], quat, arr[:, 7:8]], axis=1)
    return out.astype(np.float32)


def rgb_from_signed(rgb: np.ndarray) -> np.ndarray:
    """RGB scaled to [-1, 1] (3DDA's storage) -> uint8, exactly.

    ``round((x + 1) / 2 * 255)``; values outside [-1, 1] by more than 1e-3
    are refused (they would mean the data are not in this scale).
    """
    arr = np.asarray(rgb, dtype=np.float64)
    if not np.isfinite(arr).all():
        raise ValueError("rgb: contains NaN or inf")
    lo, hi = float(arr.min()), float(arr.max())
    if lo < -1.001 or hi > 1.001:
        raise ValueError(f"rgb: expected values in [-1, 1] (3DDA's scaling), got range [{lo:.3f}, {hi:.3f}]")
    return np.clip(np.rint((arr + 1.0) / 2.0 * 255.0), 0, 255).astype(np.uint8)


def to_numpy(value: Any) -> np.ndarray:
    if hasattr(value, "detach"):  # a torch tensor
        return value.detach().cpu().numpy()
    return np.asarray(value)


def select_tasks(found: Sequence[str], wanted: Sequence[str] | None, where: Path) -> set[str]:
    if wanted is None:
        return set(found)
    missing = sorted(set(wanted) - set(found))
    if missing:
        raise InvalidInputError(f"tasks {missing} not found in {where}; available: {sorted(set(found))}")
    return set(wanted)
