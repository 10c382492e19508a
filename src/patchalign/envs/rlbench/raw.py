"""Raw RLBench demos (``episodeN/low_dim_obs.pkl``, RGB and depth PNGs) -> keyframe episodes,
with RLBench's depth decoding and camera conventions (:mod:`.format` lists the facts used)."""

from __future__ import annotations

import logging
import math
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from patchalign.envs.conversion import ConversionSummary, open_output_store, restricted_loads
from patchalign.envs.rlbench.format import RLBENCH_DEPTH_SCALE, RLBENCH_QUATERNION_ORDER, poses_to_xyzw, select_tasks
from patchalign.envs.rlbench.instructions import (
    InstructionResolver,
    InstructionTable,
    load_instructions,
    read_variation_descriptions,
    task_of_episode,
    variation_of_episode,
)
from patchalign.envs.keyframes import (
    DEFAULT_REST_COOLDOWN,
    DEFAULT_VELOCITY_ATOL,
    discover_keyframes,
    keyframe_observation_frames,
)
from patchalign.errors import InputNotFoundError, InvalidInputError

if TYPE_CHECKING:
    from patchalign.data import Episode, EpisodeStore

logger = logging.getLogger(__name__)

# ================================================================ raw demos
class RLBenchDemoStandIn:
    """Takes the place of ``rlbench.demo.Demo`` when unpickling (no rlbench needed)."""

    @property
    def observations(self) -> list[Any]:
        obs = self.__dict__.get("_observations")
        if not isinstance(obs, list):
            raise InvalidInputError("the pickled Demo has no list of observations ('_observations')")
        return obs


class RLBenchObservationStandIn:
    """Takes the place of ``rlbench.backend.observation.Observation``; keeps every attribute."""


def _rlbench_resolver(module: str, name: str) -> type | None:
    if module.split(".")[0] != "rlbench":
        return None
    if name == "Demo":
        return RLBenchDemoStandIn
    if name == "Observation":
        return RLBenchObservationStandIn
    return None


def read_low_dim_obs(path: str | os.PathLike) -> list[Any]:
    """Unpickle RLBench's ``low_dim_obs.pkl`` without the rlbench package.

    Returns:
        the observations (stand-ins with RLBench's attributes:
        ``gripper_pose`` (7,), ``gripper_open``, ``joint_velocities`` (J,),
        ``misc`` dict with the camera parameters).
    """
    path = Path(path)
    content = restricted_loads(path.read_bytes(), source=str(path), resolver=_rlbench_resolver)
    if isinstance(content, RLBenchDemoStandIn):
        observations = content.observations
    elif isinstance(content, list):
        observations = content
    else:
        raise InvalidInputError(f"{path}: expected a pickled rlbench Demo (or a list of observations), got "
                                f"{type(content).__name__}")
    if not observations:
        raise InvalidInputError(f"{path}: the demo has no observations")
    for i, obs in enumerate(observations):
        for attribute in ("gripper_pose", "gripper_open", "joint_velocities", "misc"):
            if getattr(obs, attribute, None) is None:
                raise InvalidInputError(f"{path}: observation {i} has no '{attribute}'")
    return observations


def decode_rlbench_depth(image: np.ndarray, near: float, far: float) -> np.ndarray:
    """RLBench's RGB-encoded depth PNG -> metric depth.

    Args:
        image: ``(H, W, 3)`` uint8, a 24-bit integer per pixel (R high byte).
        near: the camera's near plane (m).
        far: the camera's far plane (m).

    Returns:
        ``(H, W)`` float64 depth along the optical axis (m).
    """
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"depth image: expected (H, W, 3) uint8 with the depth packed in RGB, got {img.shape} {img.dtype}")
    if not (math.isfinite(near) and math.isfinite(far) and 0 <= near < far):
        raise ValueError(f"depth image: expected 0 <= near < far, got near={near}, far={far}")
    packed = (img[..., 0].astype(np.int64) << 16) | (img[..., 1].astype(np.int64) << 8) | img[..., 2].astype(np.int64)
    normalised = packed / RLBENCH_DEPTH_SCALE
    return near + normalised * (far - near)


def rlbench_camera_to_opencv(intrinsics: np.ndarray, extrinsics: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RLBench/PyRep camera matrices -> the OpenCV convention of the contracts.

    PyRep's intrinsics carry negative focal lengths (its camera x and y point
    opposite to OpenCV's). Flipping those axes, ``F = diag(sign fx, sign fy, 1)``,
    gives ``K F`` with positive focal lengths and the camera-to-world rotation
    ``R F``; the back-projected points are unchanged.

    Args:
        intrinsics: ``(3, 3)`` as stored in ``misc['{cam}_camera_intrinsics']``.
        extrinsics: ``(4, 4)`` camera-to-world, ``misc['{cam}_camera_extrinsics']``.

    Returns:
        ``(K (3, 3), E (4, 4))`` float64 OpenCV intrinsics and camera-to-world.
    """
    k = np.asarray(intrinsics, dtype=np.float64)
    e = np.asarray(extrinsics, dtype=np.float64)
    if k.shape != (3, 3) or e.shape != (4, 4):
        raise ValueError(f"camera: expected intrinsics (3, 3) and extrinsics (4, 4), got {k.shape} and {e.shape}")
    if not (np.isfinite(k).all() and np.isfinite(e).all()):
        raise ValueError("camera: intrinsics/extrinsics contain NaN or inf")
    if abs(k[0, 1]) > 1e-9 or abs(k[1, 0]) > 1e-9 or not np.allclose(k[2], [0.0, 0.0, 1.0]) or k[0, 0] == 0 or k[1, 1] == 0:
        raise ValueError(f"camera: intrinsics are not a pinhole matrix [[fx,0,cx],[0,fy,cy],[0,0,1]]: {k.tolist()}")
    rotation = e[:3, :3]
    if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-4) or not np.allclose(e[3], [0, 0, 0, 1]):
        raise ValueError("camera: extrinsics are not a rigid camera-to-world transform")
    flip = np.diag([np.sign(k[0, 0]), np.sign(k[1, 1]), 1.0])
    k_cv = k @ flip
    e_cv = e.copy()
    e_cv[:3, :3] = rotation @ flip
    return k_cv, e_cv


@dataclass
class RawDemo:
    """One raw RLBench demo (low-dim data loaded, images read on demand).

    Attributes:
        folder: the ``episodeN`` folder.
        task: task name.
        variation: variation index.
        number: N of ``episodeN``.
        descriptions: the variation's instructions (may be empty).
        poses: ``(T, 8)`` float64 gripper pose + open state (quaternion as stored).
        joint_velocities: ``(T, J)`` rad/s.
        misc: per-frame ``misc`` dicts (camera parameters).
    """

    folder: Path
    task: str
    variation: int
    number: int
    descriptions: list[str]
    poses: np.ndarray
    joint_velocities: np.ndarray
    misc: list[dict[str, Any]]

    @property
    def num_frames(self) -> int:
        return int(self.poses.shape[0])

    def camera(self, camera: str, frame: int) -> tuple[np.ndarray, np.ndarray, float, float]:
        """OpenCV ``(K (3,3), E (4,4))`` and ``(near, far)`` of ``camera`` at ``frame``."""
        misc = self.misc[frame]
        keys = [f"{camera}_camera_{part}" for part in ("intrinsics", "extrinsics", "near", "far")]
        missing = [key for key in keys if key not in misc]
        if missing:
            raise InvalidInputError(f"{self.folder}: observation {frame} misc lacks {missing} (camera {camera!r} not "
                                    "recorded?)")
        k, e = rlbench_camera_to_opencv(misc[keys[0]], misc[keys[1]])
        return k, e, float(misc[keys[2]]), float(misc[keys[3]])

    def rgb(self, camera: str, frame: int) -> np.ndarray:
        """``(H, W, 3)`` uint8 image of ``camera`` at ``frame``."""
        img = _read_png(self.folder / f"{camera}_rgb" / f"{frame}.png")
        if img.ndim != 3 or img.shape[2] < 3:
            raise InvalidInputError(f"{self.folder / f'{camera}_rgb' / f'{frame}.png'}: expected an RGB image, got "
                                    f"shape {img.shape}")
        return img[..., :3]

    def depth(self, camera: str, frame: int) -> np.ndarray:
        """``(H, W)`` float64 metric depth of ``camera`` at ``frame``."""
        path = self.folder / f"{camera}_depth" / f"{frame}.png"
        img = _read_png(path)
        _, _, near, far = self.camera(camera, frame)
        try:
            return decode_rlbench_depth(img, near, far)
        except ValueError as err:
            raise InvalidInputError(f"{path}: {err}") from err


def _read_png(path: Path) -> np.ndarray:
    from PIL import Image

    if not path.is_file():
        raise InputNotFoundError(f"missing image {path}")
    with Image.open(path) as img:
        img.load()
        if img.mode not in ("RGB", "RGBA", "L"):
            img = img.convert("RGB")
        return np.asarray(img)


def read_raw_demo(episode_dir: str | os.PathLike) -> RawDemo:
    """Read the low-dim part of one raw RLBench demo folder ``episodeN``.

    The task and variation come from the layout
    ``{task}/{variationV | all_variations}/episodes/episodeN`` (PerAct's
    ``variation_number.pkl`` when present); the instructions from
    ``variation_descriptions.pkl`` in the episode folder (PerAct) or in the
    variation folder (RLBench).
    """
    folder = Path(episode_dir)
    match = re.fullmatch(r"episode(\d+)", folder.name)
    if match is None:
        raise InvalidInputError(f"{folder}: expected a folder named episode{{N}}")
    observations = read_low_dim_obs(folder / "low_dim_obs.pkl")
    poses = []
    velocities = []
    for i, obs in enumerate(observations):
        pose = np.asarray(obs.gripper_pose, dtype=np.float64).reshape(-1)
        if pose.shape != (7,):
            raise InvalidInputError(f"{folder}: observation {i}: gripper_pose should have 7 values (xyz + quaternion "
                                    f"xyzw), got {pose.shape}")
        poses.append(np.concatenate([pose, [float(obs.gripper_open)]]))
        velocities.append(np.asarray(obs.joint_velocities, dtype=np.float64).reshape(-1))
    if len({v.shape for v in velocities}) != 1:
        raise InvalidInputError(f"{folder}: joint_velocities change length between observations")
    descriptions: list[str] = []
    for candidate in (folder / "variation_descriptions.pkl", folder.parent.parent / "variation_descriptions.pkl"):
        if candidate.is_file():
            descriptions = read_variation_descriptions(candidate)
            break
    return RawDemo(
        folder=folder,
        task=task_of_episode(folder),
        variation=variation_of_episode(folder),
        number=int(match.group(1)),
        descriptions=descriptions,
        poses=np.stack(poses),
        joint_velocities=np.stack(velocities),
        misc=[dict(obs.misc) for obs in observations],
    )


def _resize_frame(
    rgb: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray, size: tuple[int, int] | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Resize one camera frame to ``size = (H, W)``; intrinsics follow.

    RGB is resampled bilinearly, depth by nearest neighbour (blending depths
    across an edge invents points in mid-air). PIL maps output pixel j to
    input coordinate ``(j + 0.5) s - 0.5`` (s = input / output size), hence
    ``f' = f / s`` and ``c' = (c + 0.5) / s - 0.5`` in the pixel-index
    convention.
    """
    h, w = depth.shape
    if size is None or tuple(size) == (h, w):
        return rgb, depth, intrinsics
    from PIL import Image

    out_h, out_w = int(size[0]), int(size[1])
    if out_h < 1 or out_w < 1:
        raise InvalidInputError(f"image_size: expected positive (H, W), got {size}")
    rgb_out = np.asarray(Image.fromarray(rgb).resize((out_w, out_h), Image.Resampling.BILINEAR))
    depth_out = np.asarray(Image.fromarray(depth.astype(np.float32), mode="F").resize((out_w, out_h), Image.Resampling.NEAREST))
    sx, sy = w / out_w, h / out_h
    k = intrinsics.copy()
    k[0, 0], k[1, 1] = k[0, 0] / sx, k[1, 1] / sy
    k[0, 2], k[1, 2] = (k[0, 2] + 0.5) / sx - 0.5, (k[1, 2] + 0.5) / sy - 0.5
    return rgb_out, depth_out.astype(np.float64), k


def _raw_episode(
    demo: RawDemo,
    cameras: list[str],
    image_size: tuple[int, int] | None,
    quaternion_order: str,
    velocity_atol: float,
    rest_cooldown: int,
    episode_cls: type,
) -> "Episode":
    from patchalign.data.episode import pcd_from_depth

    keyframes = discover_keyframes(
        demo.poses[:, 7], demo.joint_velocities, velocity_atol=velocity_atol, rest_cooldown=rest_cooldown
    )
    if keyframes.size == 0:
        raise InvalidInputError(f"{demo.folder}: a demo of {demo.num_frames} frame(s) has no keyframe")
    obs_frames = keyframe_observation_frames(keyframes)
    poses = poses_to_xyzw(demo.poses, order=quaternion_order, name=f"{demo.folder / 'low_dim_obs.pkl'}: gripper_pose")
    rgb_frames, depth_frames, extrinsics = [], [], []
    intrinsics: list[np.ndarray] = []
    for t, frame in enumerate(obs_frames):
        rgbs, depths, extr = [], [], []
        for c, camera in enumerate(cameras):
            k, e, _, _ = demo.camera(camera, int(frame))
            rgb, depth, k = _resize_frame(demo.rgb(camera, int(frame)), demo.depth(camera, int(frame)), k, image_size)
            if rgb.shape[:2] != depth.shape:
                raise InvalidInputError(f"{demo.folder}: {camera} frame {frame}: rgb {rgb.shape[:2]} and depth "
                                        f"{depth.shape} differ in size")
            if t == 0:
                intrinsics.append(k)
            elif not np.allclose(k, intrinsics[c], rtol=1e-6, atol=1e-6):
                raise InvalidInputError(f"{demo.folder}: {camera} intrinsics change between frames; expected a fixed "
                                        "camera model")
            rgbs.append(rgb.transpose(2, 0, 1))
            depths.append(depth)
            extr.append(e)
        rgb_frames.append(np.stack(rgbs))
        depth_frames.append(np.stack(depths))
        extrinsics.append(np.stack(extr))
    depth_arr = np.stack(depth_frames).astype(np.float32)
    intr_arr = np.stack(intrinsics)
    extr_arr = np.stack(extrinsics)
    return episode_cls(
        rgb=np.ascontiguousarray(np.stack(rgb_frames), dtype=np.uint8),
        pcd=pcd_from_depth(depth_arr, intr_arr, extr_arr),
        proprio=poses[obs_frames],
        action=poses[keyframes],
        instruction="",
        task=demo.task,
        cameras=cameras,
        seed=demo.number,
        keyframes=np.arange(keyframes.size, dtype=np.int64),
        intrinsics=intr_arr,
        extrinsics=extr_arr,
        depth=depth_arr,
        meta={
            "source": "rlbench_raw",
            "variation": demo.variation,
            "keyframe_only": True,
            "quaternion_order_in": quaternion_order,
            "observation_frames": obs_frames.tolist(),
            "keyframe_frames": keyframes.tolist(),
            "num_demo_frames": demo.num_frames,
        },
    )


def convert_rlbench_raw(
    src: str | os.PathLike,
    out_store: "str | os.PathLike | EpisodeStore",
    *,
    cameras: Sequence[str] = ("front",),
    image_size: tuple[int, int] | None = None,
    tasks: Sequence[str] | None = None,
    instructions: str | os.PathLike | InstructionTable | None = None,
    quaternion_order: str = RLBENCH_QUATERNION_ORDER,
    velocity_atol: float = DEFAULT_VELOCITY_ATOL,
    rest_cooldown: int = DEFAULT_REST_COOLDOWN,
    append: bool = False,
) -> ConversionSummary:
    """Convert raw RLBench demos into keyframe-only episodes.

    Every ``episodeN`` folder with a ``low_dim_obs.pkl`` below ``src`` is
    read; keyframes come from :func:`discover_keyframes`; frame t observes
    the scene at ``[0, k_0, ..., k_{K-2}][t]`` and targets the pose at
    ``k_t``. The point clouds are back-projected from the depth PNGs with the
    recorded camera parameters (converted to OpenCV).

    Args:
        src: a folder of raw demos (``{task}/{variationV}/episodes/episodeN``).
        out_store: the store to write (created unless ``append``).
        cameras: RLBench camera names (``front``, ``wrist``, ``left_shoulder``,
            ``right_shoulder``, ``overhead``).
        image_size: ``(H, W)`` to resize to; default: as recorded.
        tasks: only these tasks (default: all found).
        instructions: used when a demo has no ``variation_descriptions.pkl``.
        quaternion_order: order of the stored quaternions (RLBench: xyzw).
        velocity_atol, rest_cooldown: the keyframe rule's parameters.
        append: add to an existing store.
    """
    from patchalign.data import Episode

    src = Path(src)
    folders = sorted({p.parent for p in src.rglob("low_dim_obs.pkl")}, key=lambda p: (str(p.parent), _number(p.name)))
    if not folders:
        raise InputNotFoundError(f"no episode folders with low_dim_obs.pkl below {src}")
    keep = select_tasks([task_of_episode(f) for f in folders], tasks, src)
    table = instructions if isinstance(instructions, InstructionTable) or instructions is None else load_instructions(instructions)
    store = open_output_store(out_store, append=append, metadata={"source": "rlbench_raw", "cameras": list(cameras)})
    summary = ConversionSummary(store_path=store.path)
    resolver = InstructionResolver(table, store.path, summary)
    for folder in folders:
        if task_of_episode(folder) not in keep:
            continue
        demo = read_raw_demo(folder)
        episode = _raw_episode(demo, list(cameras), image_size, quaternion_order, velocity_atol, rest_cooldown, Episode)
        instruction, instruction_meta = resolver.resolve(demo.task, demo.variation, demo.descriptions)
        episode.instruction = instruction
        episode.meta.update(instruction_meta)
        episode.meta["folder"] = str(folder.relative_to(src)) if folder != src else folder.name
        store.write_episode(episode)
        summary.count(demo.task)
    return summary


def _number(name: str) -> int:
    digits = re.sub(r"\D", "", name)
    return int(digits) if digits else -1
