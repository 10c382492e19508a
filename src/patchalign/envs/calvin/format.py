"""The CALVIN data set -> dense episodes, one per language segment (method spec §7).

Layout (``shared/spec/formats.md``)::

    ROOT/{training,validation}/episode_%07d.npz        one file per frame
    ROOT/{split}/lang_annotations/auto_lang_ann.npy    language segments
    ROOT/{split}/ep_start_end_ids.npy                  contiguous recordings
    ROOT/{split}/.hydra/merged_config.yaml             camera parameters

Each language segment (an inclusive frame range with an instruction and a
task id) becomes one :class:`~patchalign.data.Episode`: every frame of the
segment, the static camera's RGB and back-projected point cloud,
``proprio[t]`` the tool pose at frame t and ``action[t]`` the pose at frame
t + 1 (a dense store); keyframes are the gripper changes plus the last frame.
The paper trains in trajectory mode; the sampler
(``SamplerConfig(mode="trajectory", trajectory_to_keyframe=True)``) cuts the
path to the next keyframe into L points, so no resampling happens here.

Facts of CALVIN this module relies on (from calvin_env and pybullet source,
found with the project's code search; our words):

* ``robot_obs`` is tcp xyz (3), tcp Euler angles (3), gripper width (1),
  7 arm joints, and the last gripper action (-1 close / +1 open). The Euler
  angles are pybullet's ``getEulerFromQuaternion`` of the tcp orientation,
  and the env turns absolute Euler targets back with
  ``getQuaternionFromEuler``. pybullet's convention is roll/pitch/yaw about
  the fixed x, y, z axes: R = Rz(yaw) Ry(pitch) Rx(roll) (extrinsic XYZ).
  3D Diffuser Actor converted them as pytorch3d's *intrinsic* "XYZ" instead
  (R = Rx Ry Rz), a different rotation whenever two angles are non-zero; we
  follow the simulator.
* The static camera is a pybullet camera: the view matrix V (world to an
  OpenGL camera: x right, y up, looking down -z), a vertical field of view,
  square pixels. pybullet renders pixel (column u, row v) through NDC
  x = 2 (u + 0.5) / W - 1, y = 1 - 2 (v + 0.5) / H: its principal point is
  ((W - 1) / 2, (H - 1) / 2) in integer pixel coordinates. We back-project
  with exactly that. CALVIN's own ``deproject`` uses (W // 2, H // 2), half a
  pixel off (a 2.6 mm median shift of the static point cloud); reader and
  evaluation adapter share :meth:`CalvinStaticCamera.intrinsics`, so training
  and evaluation agree either way.
* Language segment ranges are inclusive: CALVIN's and 3DDA's loaders read
  ``range(start, end + 1)``.
* The standard static camera (the data set's ``merged_config.yaml``):
  fov 10 deg, 200 x 200, look-from (2.8715, -2.1666, 2.5552), look-at
  (-0.0262, -0.0302, 0.3920), up (0.4041, 0.2263, 0.8863). 3DDA hard-codes
  the view matrix of exactly this camera. (``formats.md`` lists other
  look-from/look-at numbers; they do not match CALVIN's config and are not
  used.)
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from patchalign.envs.conversion import ConversionSummary, open_output_store, restricted_loads
from patchalign.envs.keyframes import discover_keyframes
from patchalign.errors import InputNotFoundError, InvalidInputError

if TYPE_CHECKING:
    from patchalign.data import Episode, EpisodeStore

logger = logging.getLogger(__name__)

__all__ = [
    "CALVIN_TASKS",
    "PAPER_TASKS",
    "PAPER_TASK_IDS",
    "STANDARD_STATIC_CAMERA",
    "CalvinFrame",
    "CalvinStaticCamera",
    "LanguageSegment",
    "calvin_episode",
    "convert_calvin",
    "euler_xyz_to_quaternion",
    "gripper_action_to_openness",
    "instructions_of_store_tasks",
    "load_static_camera",
    "quaternion_to_euler_xyz",
    "read_calvin_frame",
    "read_language_segments",
    "resolve_tasks",
    "robot_obs_to_pose",
]

# The paper's six CALVIN tasks (Table II labels) -> CALVIN task ids. The
# paper names the tasks only by these labels; the block colour and direction
# are our reading of them (method spec §7), kept as data so a user can diff it.
PAPER_TASK_IDS: dict[str, str] = {
    "lift slider": "lift_red_block_slider",
    "open drawer": "open_drawer",
    "move slider right": "move_slider_right",
    "stack block": "stack_block",
    "rotate block": "rotate_red_block_right",
    "push block": "push_red_block_left",
}
PAPER_TASKS: tuple[str, ...] = tuple(PAPER_TASK_IDS)

# Every task id of CALVIN's task oracle (conf/tasks/new_playtable_tasks.yaml).
CALVIN_TASKS: tuple[str, ...] = (
    *(f"rotate_{c}_block_{d}" for c in ("red", "blue", "pink") for d in ("right", "left")),
    *(f"push_{c}_block_{d}" for c in ("red", "blue", "pink") for d in ("right", "left")),
    "move_slider_left", "move_slider_right", "open_drawer", "close_drawer",
    *(f"lift_{c}_block_{w}" for c in ("red", "blue", "pink") for w in ("table", "slider", "drawer")),
    "place_in_slider", "place_in_drawer", "push_into_drawer", "stack_block", "unstack_block",
    "turn_on_lightbulb", "turn_off_lightbulb", "turn_on_led", "turn_off_led",
)  # fmt: skip

ROBOT_OBS_DIM = 15
ENV_ACTION_LAYOUT = "absolute tcp xyz, euler xyz (pybullet), gripper -1 close / +1 open"
SCENE_OBS_DIM = 24
ACTION_DIM = 7

# The static camera of CALVIN's standard config (see the module docstring).
STANDARD_STATIC_CAMERA: dict[str, Any] = {
    "fov": 10.0,
    "width": 200,
    "height": 200,
    "look_from": (2.871459009488717, -2.166602199425597, 2.555159848480571),
    "look_at": (-0.026242351159453392, -0.0302329882979393, 0.3920000493526459),
    "up_vector": (0.4041403970338857, 0.22629790978217404, 0.8862616969685161),
}


# ================================================================ rotations
def euler_xyz_to_quaternion(euler: np.ndarray) -> np.ndarray:
    """CALVIN / pybullet Euler angles -> unit quaternions, xyzw.

    Roll, pitch, yaw about the fixed x, y, z axes: the rotation is
    Rz(yaw) Ry(pitch) Rx(roll), i.e. q = qz * qy * qx (what pybullet's
    ``getQuaternionFromEuler`` computes). The sign is fixed to w >= 0.

    Args:
        euler: ``(..., 3)`` roll, pitch, yaw in radians.

    Returns:
        ``(..., 4)`` float64 quaternions x, y, z, w.
    """
    e = np.asarray(euler, dtype=np.float64)
    if e.shape[-1:] != (3,):
        raise ValueError(f"euler: expected shape (..., 3) roll, pitch, yaw, got {e.shape}")
    if not np.isfinite(e).all():
        raise ValueError("euler: contains NaN or inf")
    half = e / 2.0
    ca, cb, cc = np.cos(half[..., 0]), np.cos(half[..., 1]), np.cos(half[..., 2])
    sa, sb, sc = np.sin(half[..., 0]), np.sin(half[..., 1]), np.sin(half[..., 2])
    q = np.stack(
        [
            sa * cb * cc - ca * sb * sc,
            ca * sb * cc + sa * cb * sc,
            ca * cb * sc - sa * sb * cc,
            ca * cb * cc + sa * sb * sc,
        ],
        axis=-1,
    )
    return np.where(q[..., 3:4] < 0, -q, q)


def quaternion_to_euler_xyz(quaternion: np.ndarray) -> np.ndarray:
    """Unit quaternions (xyzw) -> CALVIN / pybullet Euler angles.

    The inverse of :func:`euler_xyz_to_quaternion` (pitch in [-pi/2, pi/2]);
    at gimbal lock (|pitch| = pi/2) roll is set to 0.

    Args:
        quaternion: ``(..., 4)`` x, y, z, w.

    Returns:
        ``(..., 3)`` float64 roll, pitch, yaw in radians.
    """
    import torch

    from patchalign.geometry import quaternion_to_matrix

    q = torch.as_tensor(np.asarray(quaternion, dtype=np.float64))
    r = quaternion_to_matrix(q, order="xyzw").numpy()
    # R = Rz(c) Ry(b) Rx(a): R[2,0] = -sin b, R[2,1] = cos b sin a, R[2,2] = cos b cos a,
    # R[1,0] = sin c cos b, R[0,0] = cos c cos b.
    pitch = np.arcsin(np.clip(-r[..., 2, 0], -1.0, 1.0))
    locked = np.abs(r[..., 2, 0]) > 1.0 - 1e-9
    roll = np.where(locked, 0.0, np.arctan2(r[..., 2, 1], r[..., 2, 2]))
    # With roll = 0 at the lock, R[0,1] = -sin c and R[1,1] = cos c.
    yaw = np.where(locked, np.arctan2(-r[..., 0, 1], r[..., 1, 1]), np.arctan2(r[..., 1, 0], r[..., 0, 0]))
    return np.stack([roll, pitch, yaw], axis=-1)


def gripper_action_to_openness(gripper_action: np.ndarray) -> np.ndarray:
    """CALVIN's gripper command (-1 close, +1 open) -> openness in {0, 1}."""
    g = np.asarray(gripper_action, dtype=np.float64)
    if not np.isfinite(g).all():
        raise ValueError("gripper action: contains NaN or inf")
    return (g > 0).astype(np.float64)


def robot_obs_to_pose(robot_obs: np.ndarray) -> np.ndarray:
    """CALVIN ``robot_obs`` -> our 8-vector pose.

    Args:
        robot_obs: ``(..., 15)``: tcp xyz, tcp Euler xyz, gripper width,
            7 joints, gripper action.

    Returns:
        ``(..., 8)`` float32 xyz, quaternion xyzw, openness (from the last
        gripper action, as 3DDA does: the width lags the command).
    """
    obs = np.asarray(robot_obs, dtype=np.float64)
    if obs.shape[-1:] != (ROBOT_OBS_DIM,):
        raise ValueError(f"robot_obs: expected shape (..., {ROBOT_OBS_DIM}), got {obs.shape}")
    quat = euler_xyz_to_quaternion(obs[..., 3:6])
    openness = gripper_action_to_openness(obs[..., 14:15])
    return np.concatenate([obs[..., :3], quat, openness], axis=-1).astype(np.float32)


# ================================================================== camera
@dataclass(frozen=True)
class CalvinStaticCamera:
    """CALVIN's static camera (a pybullet camera).

    Attributes:
        view_matrix: ``(4, 4)`` world -> OpenGL camera (x right, y up,
            looking down -z), i.e. pybullet's column-major 16-tuple reshaped
            and transposed.
        fov_deg: vertical field of view (degrees).
        width, height: image size (pixels).
        source: where the parameters came from (config path or "standard").
    """

    view_matrix: np.ndarray
    fov_deg: float
    width: int
    height: int
    source: str = "standard"

    @classmethod
    def from_pybullet(cls, view_matrix: Sequence[float], fov_deg: float, width: int, height: int, *, source: str = "env") -> "CalvinStaticCamera":
        """From pybullet's flat column-major view matrix (``camera.viewMatrix``)."""
        flat = np.asarray(view_matrix, dtype=np.float64).reshape(-1)
        if flat.shape != (16,):
            raise ValueError(f"view matrix: expected 16 values, got {flat.shape}")
        return cls(flat.reshape(4, 4).T, float(fov_deg), int(width), int(height), source)

    @classmethod
    def look_at(
        cls,
        look_from: Sequence[float],
        look_at: Sequence[float],
        up_vector: Sequence[float],
        fov_deg: float,
        width: int,
        height: int,
        *,
        source: str = "standard",
    ) -> "CalvinStaticCamera":
        """The view matrix pybullet's ``computeViewMatrix`` builds (a gluLookAt)."""
        eye, target, up = (np.asarray(v, dtype=np.float64) for v in (look_from, look_at, up_vector))
        forward = target - eye
        if np.linalg.norm(forward) < 1e-9:
            raise ValueError("camera: look_from and look_at coincide")
        forward /= np.linalg.norm(forward)
        side = np.cross(forward, up)
        if np.linalg.norm(side) < 1e-9:
            raise ValueError("camera: the up vector is parallel to the viewing direction")
        side /= np.linalg.norm(side)
        true_up = np.cross(side, forward)
        view = np.eye(4)
        view[0, :3], view[1, :3], view[2, :3] = side, true_up, -forward
        view[:3, 3] = -view[:3, :3] @ eye
        return cls(view, float(fov_deg), int(width), int(height), source)

    def __post_init__(self) -> None:
        v = np.asarray(self.view_matrix, dtype=np.float64)
        if v.shape != (4, 4) or not np.isfinite(v).all():
            raise ValueError(f"camera: view matrix must be a finite (4, 4), got {v.shape}")
        if not (0.0 < self.fov_deg < 180.0) or self.width < 1 or self.height < 1:
            raise ValueError(f"camera: bad fov {self.fov_deg} or size {self.width}x{self.height}")

    @property
    def focal(self) -> float:
        """Focal length in pixels: H / (2 tan(fov / 2))."""
        return self.height / (2.0 * math.tan(math.radians(self.fov_deg) / 2.0))

    def intrinsics(self) -> np.ndarray:
        """``(3, 3)`` OpenCV pinhole matrix of pybullet's projection: centre ((W - 1) / 2, (H - 1) / 2)."""
        f = self.focal
        return np.array([[f, 0.0, (self.width - 1) / 2.0], [0.0, f, (self.height - 1) / 2.0], [0.0, 0.0, 1.0]])

    def extrinsics(self) -> np.ndarray:
        """``(4, 4)`` camera-to-world in the OpenCV convention.

        OpenGL's camera has y up and looks down -z; OpenCV's has y down and
        looks down +z, so the OpenCV axes are the OpenGL ones times
        diag(1, -1, -1).
        """
        return np.linalg.inv(self.view_matrix) @ np.diag([1.0, -1.0, -1.0, 1.0])

    def point_cloud(self, depth: np.ndarray) -> np.ndarray:
        """Back-project a static depth image.

        Args:
            depth: ``(H, W)`` metric depth (m), H, W as the camera's.

        Returns:
            ``(3, H, W)`` float32 world xyz (m); NaN where depth <= 0.
        """
        from patchalign.data.episode import pcd_from_depth

        d = np.asarray(depth, dtype=np.float64)
        if d.shape != (self.height, self.width):
            raise ValueError(f"depth: expected ({self.height}, {self.width}) for this camera, got {d.shape}")
        return pcd_from_depth(d[None, None], self.intrinsics()[None], self.extrinsics()[None, None])[0, 0]


def load_static_camera(split_dir: str | os.PathLike) -> CalvinStaticCamera:
    """The static camera of a CALVIN split: from its ``.hydra/merged_config.yaml``.

    Looks in ``split_dir/.hydra/`` and ``split_dir/../.hydra/``; without a
    config the standard constants are used and a warning is logged.

    Raises:
        ValueError: a config exists but holds no static camera, or PyYAML
            is missing to read it.
    """
    split_dir = Path(split_dir)
    for candidate in (split_dir / ".hydra" / "merged_config.yaml", split_dir.parent / ".hydra" / "merged_config.yaml"):
        if candidate.is_file():
            return _camera_from_config(candidate)
    logger.warning(
        "no .hydra/merged_config.yaml in %s: using CALVIN's standard static camera (fov 10, 200x200, look-from %s)",
        split_dir,
        STANDARD_STATIC_CAMERA["look_from"],
    )
    cfg = STANDARD_STATIC_CAMERA
    return CalvinStaticCamera.look_at(
        cfg["look_from"], cfg["look_at"], cfg["up_vector"], cfg["fov"], cfg["width"], cfg["height"], source="standard"
    )


def _camera_from_config(path: Path) -> CalvinStaticCamera:
    try:
        import yaml
    except ImportError as err:
        raise InvalidInputError(f"{path}: reading CALVIN's camera config needs PyYAML (pip install pyyaml)") from err
    try:
        config = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise InvalidInputError(f"{path}: not readable YAML ({err})") from err
    static = _find_static_camera(config)
    if static is None:
        raise InvalidInputError(f"{path}: no static camera (a 'cameras: static:' entry with look_from/look_at/fov) "
                                "found")
    try:
        return CalvinStaticCamera.look_at(
            static["look_from"], static["look_at"], static["up_vector"], float(static["fov"]),
            int(static["width"]), int(static["height"]), source=str(path),
        )  # fmt: skip
    except (KeyError, TypeError, ValueError) as err:
        raise InvalidInputError(f"{path}: static camera entry is incomplete ({type(err).__name__}: {err})") from err


def _find_static_camera(node: Any) -> dict[str, Any] | None:
    """The first ``cameras.static`` mapping with a look-at camera, searched depth-first."""
    if isinstance(node, dict):
        cameras = node.get("cameras")
        if isinstance(cameras, dict) and isinstance(cameras.get("static"), dict) and "look_from" in cameras["static"]:
            return cameras["static"]
        for value in node.values():
            found = _find_static_camera(value)
            if found is not None:
                return found
    elif isinstance(node, list):
        for value in node:
            found = _find_static_camera(value)
            if found is not None:
                return found
    return None


# ================================================================== frames
@dataclass(frozen=True)
class CalvinFrame:
    """One CALVIN frame, validated.

    Attributes:
        rgb_static: ``(H, W, 3)`` uint8.
        depth_static: ``(H, W)`` float metres.
        robot_obs: ``(15,)``.
        scene_obs: ``(24,)``.
        actions: ``(7,)`` absolute tcp xyz, Euler xyz, gripper (-1 / 1).
        rgb_gripper, depth_gripper: the gripper camera, when stored.
    """

    rgb_static: np.ndarray
    depth_static: np.ndarray
    robot_obs: np.ndarray
    scene_obs: np.ndarray
    actions: np.ndarray
    rgb_gripper: np.ndarray | None = None
    depth_gripper: np.ndarray | None = None


def frame_path(split_dir: Path, index: int) -> Path:
    """``split_dir/episode_%07d.npz``."""
    return split_dir / f"episode_{index:07d}.npz"


def read_calvin_frame(path: str | os.PathLike) -> CalvinFrame:
    """Read one ``episode_XXXXXXX.npz``.

    Raises:
        FileNotFoundError: no such file.
        ValueError: a key is missing or has the wrong shape (file and key named).
    """
    path = Path(path)
    if not path.is_file():
        raise InputNotFoundError(f"missing CALVIN frame {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in data.files}
    except (OSError, ValueError, EOFError) as err:
        raise InvalidInputError(f"{path}: not a readable .npz ({err})") from err

    def need(key: str, shape: tuple[int | None, ...], kind: str) -> np.ndarray:
        if key not in arrays:
            raise InvalidInputError(f"{path}: key '{key}' missing (has {sorted(arrays)})")
        arr = arrays[key]
        if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
            raise InvalidInputError(f"{path}: '{key}' should have shape "
                                    f"{tuple('*' if s is None else s for s in shape)}, got {arr.shape}")
        if kind == "uint8" and arr.dtype != np.uint8:
            raise InvalidInputError(f"{path}: '{key}' should be uint8, got {arr.dtype}")
        if kind == "float" and not np.issubdtype(arr.dtype, np.floating):
            raise InvalidInputError(f"{path}: '{key}' should be float, got {arr.dtype}")
        return arr

    rgb = need("rgb_static", (None, None, 3), "uint8")
    depth = need("depth_static", (None, None), "float")
    if depth.shape != rgb.shape[:2]:
        raise InvalidInputError(f"{path}: depth_static {depth.shape} and rgb_static {rgb.shape[:2]} differ in size")
    frame = CalvinFrame(
        rgb_static=rgb,
        depth_static=depth,
        robot_obs=need("robot_obs", (ROBOT_OBS_DIM,), "float").astype(np.float64),
        scene_obs=need("scene_obs", (SCENE_OBS_DIM,), "float").astype(np.float64),
        actions=need("actions", (ACTION_DIM,), "float").astype(np.float64),
        rgb_gripper=arrays.get("rgb_gripper"),
        depth_gripper=arrays.get("depth_gripper"),
    )
    if not (np.isfinite(frame.robot_obs).all() and np.isfinite(frame.actions).all()):
        raise InvalidInputError(f"{path}: robot_obs or actions contain NaN or inf")
    return frame


# ================================================================= language
@dataclass(frozen=True)
class LanguageSegment:
    """One annotated segment: frames ``start..end`` (inclusive)."""

    index: int
    start: int
    end: int
    instruction: str
    task: str

    @property
    def num_frames(self) -> int:
        return self.end - self.start + 1


def _load_object_npy(path: Path) -> Any:
    """``np.load(path, allow_pickle=True)``, but through the restricted unpickler."""
    with open(path, "rb") as handle:
        try:
            version = np.lib.format.read_magic(handle)
            if version == (1, 0):
                _, _, dtype = np.lib.format.read_array_header_1_0(handle)
            elif version == (2, 0):
                _, _, dtype = np.lib.format.read_array_header_2_0(handle)
            else:
                raise ValueError(f"unsupported .npy format version {version}")
        except ValueError as err:
            raise InvalidInputError(f"{path}: not a readable .npy file ({err})") from err
        if dtype.hasobject:
            # numpy pickles object arrays whole after the header.
            return restricted_loads(handle.read(), source=str(path))
    return np.load(path, allow_pickle=False)


def read_language_segments(split_dir: str | os.PathLike) -> list[LanguageSegment]:
    """The language segments of ``split_dir/lang_annotations/auto_lang_ann.npy``.

    Raises:
        FileNotFoundError: no annotation file.
        ValueError: the file lacks ``info.indx``, ``language.ann`` or
            ``language.task``, or their lengths or ranges disagree.
    """
    path = Path(split_dir) / "lang_annotations" / "auto_lang_ann.npy"
    if not path.is_file():
        raise InputNotFoundError(f"no language annotations at {path}")
    content = _load_object_npy(path)
    if isinstance(content, np.ndarray) and content.dtype == object and content.shape == ():
        content = content.item()
    try:
        ranges = content["info"]["indx"]
        texts = content["language"]["ann"]
        tasks = content["language"]["task"]
    except (TypeError, KeyError, IndexError) as err:
        raise InvalidInputError(f"{path}: expected a dict with info.indx, language.ann and language.task ({err!r} "
                                "missing)") from err
    if not (len(ranges) == len(texts) == len(tasks)):
        raise InvalidInputError(f"{path}: {len(ranges)} ranges, {len(texts)} instructions and {len(tasks)} tasks: "
                                "lengths differ")
    segments = []
    for i, (rng, text, task) in enumerate(zip(ranges, texts, tasks)):
        start, end = (int(x) for x in rng)
        if end < start:
            raise InvalidInputError(f"{path}: segment {i} has end {end} < start {start}")
        segments.append(LanguageSegment(index=i, start=start, end=end, instruction=str(text), task=str(task)))
    return segments


def resolve_tasks(tasks: Sequence[str]) -> dict[str, str]:
    """Map the paper's labels or CALVIN task ids to CALVIN ids.

    Returns:
        ``{calvin_id: label}`` (the label is the paper's when known, else the id).

    Raises:
        ValueError: an unknown task, listing the known labels and ids.
    """
    if isinstance(tasks, str):
        tasks = [tasks]
    out: dict[str, str] = {}
    for task in tasks:
        if task in PAPER_TASK_IDS:
            out[PAPER_TASK_IDS[task]] = task
        elif task in CALVIN_TASKS:
            label = next((k for k, v in PAPER_TASK_IDS.items() if v == task), task)
            out[task] = label
        else:
            raise InvalidInputError(
                f"unknown CALVIN task {task!r}; the paper's tasks are {list(PAPER_TASK_IDS)} "
                f"(= {list(PAPER_TASK_IDS.values())}); CALVIN's ids are {list(CALVIN_TASKS)}"
            )
    return out


# =============================================================== conversion
def _split_dir(src: Path, split: str) -> Path:
    if (src / split / "lang_annotations").is_dir():
        return src / split
    if (src / "lang_annotations").is_dir():
        return src
    raise InputNotFoundError(f"no CALVIN split at {src / split} (expected "
                             f"{src / split}/lang_annotations/auto_lang_ann.npy)")


def _recording_ranges(split_dir: Path) -> np.ndarray | None:
    path = split_dir / "ep_start_end_ids.npy"
    if not path.is_file():
        return None
    ranges = np.load(path, allow_pickle=False)
    if ranges.ndim != 2 or ranges.shape[1] != 2:
        raise InvalidInputError(f"{path}: expected (N, 2) start/end frame ids, got {ranges.shape}")
    return ranges.astype(np.int64)


def _next_frame_exists(split_dir: Path, end: int, ranges: np.ndarray | None) -> bool:
    """Whether frame ``end + 1`` continues the recording of frame ``end``."""
    if ranges is not None:
        inside = (ranges[:, 0] <= end) & (end < ranges[:, 1])
        return bool(inside.any()) and frame_path(split_dir, end + 1).is_file()
    return frame_path(split_dir, end + 1).is_file()


def calvin_episode(
    rgb_static: np.ndarray,
    depth_static: np.ndarray,
    robot_obs: np.ndarray,
    next_robot_obs: np.ndarray,
    env_actions: np.ndarray,
    camera: CalvinStaticCamera,
    *,
    instruction: str,
    task: str,
    seed: int,
    meta: Mapping[str, Any],
    episode_cls: type | None = None,
) -> "Episode":
    """One dense episode in the layout every CALVIN store has, converted or scripted.

    Args:
        rgb_static: ``(T, H, W, 3)`` uint8 static camera images.
        depth_static: ``(T, H, W)`` metric depth of the static camera (m).
        robot_obs: ``(T, 15)`` calvin_env's ``robot_obs`` of each frame.
        next_robot_obs: ``(15,)`` the frame after the last (its pose is the last target).
        env_actions: ``(T, 7)`` the absolute actions taken at each frame (xyz, Euler, gripper).
        camera: the static camera the images come from.
        instruction, task, seed: the episode's.
        meta: free metadata (``initial_robot_obs`` / ``initial_scene_obs`` among it).

    Returns:
        the :class:`~patchalign.data.Episode`: ``rgb`` (T, 1, 3, H, W), ``pcd`` and ``depth``
        of the camera named ``static``, ``proprio[t]`` the tool pose at frame t, ``action[t]``
        the pose at frame t + 1, keyframes at the gripper changes and the last frame.
    """
    from patchalign.data.episode import pcd_from_depth

    if episode_cls is None:
        from patchalign.data import Episode as episode_cls
    rgb_static, depth_static = np.asarray(rgb_static), np.asarray(depth_static)
    t = rgb_static.shape[0]
    if depth_static.shape != (t, camera.height, camera.width) or rgb_static.shape != (t, camera.height, camera.width, 3):
        raise ValueError(f"static images: expected rgb ({t}, {camera.height}, {camera.width}, 3) and depth "
                         f"({t}, {camera.height}, {camera.width}) for this camera, got {rgb_static.shape} and "
                         f"{depth_static.shape}")
    proprio = robot_obs_to_pose(np.asarray(robot_obs))
    action = np.concatenate([proprio[1:], robot_obs_to_pose(np.asarray(next_robot_obs))[None]], axis=0)
    depth = depth_static.astype(np.float32)[:, None]
    intrinsics = camera.intrinsics()[None]
    extrinsics = np.broadcast_to(camera.extrinsics(), (t, 1, 4, 4)).copy()
    return episode_cls(
        rgb=np.ascontiguousarray(rgb_static.transpose(0, 3, 1, 2)[:, None]),
        pcd=pcd_from_depth(depth, intrinsics, extrinsics),
        proprio=proprio,
        action=action,
        instruction=instruction,
        task=task,
        cameras=["static"],
        seed=int(seed),
        keyframes=discover_keyframes(proprio[:, 7]),
        intrinsics=intrinsics,
        extrinsics=extrinsics,
        depth=depth,
        env_action=np.asarray(env_actions, dtype=np.float32),
        meta=dict(meta),
    )


def _segment_episode(
    split_dir: Path,
    segment: LanguageSegment,
    camera: CalvinStaticCamera,
    ranges: np.ndarray | None,
    label: str,
    split: str,
    episode_cls: type,
) -> "Episode":
    frames = [read_calvin_frame(frame_path(split_dir, i)) for i in range(segment.start, segment.end + 1)]
    sizes = {f.depth_static.shape for f in frames}
    if sizes != {(camera.height, camera.width)}:
        raise InvalidInputError(
            f"{split_dir}: segment {segment.index} has static images of size {sorted(sizes)}, the camera config says "
            f"{(camera.height, camera.width)}"
        )
    if _next_frame_exists(split_dir, segment.end, ranges):
        next_obs = read_calvin_frame(frame_path(split_dir, segment.end + 1)).robot_obs
    else:
        next_obs = frames[-1].robot_obs  # the recording ends here: hold the pose
    return calvin_episode(
        np.stack([f.rgb_static for f in frames]), np.stack([f.depth_static for f in frames]),
        np.stack([f.robot_obs for f in frames]), next_obs, np.stack([f.actions for f in frames]), camera,
        instruction=segment.instruction, task=segment.task, seed=segment.index, episode_cls=episode_cls,
        meta={
            "source": "calvin",
            "split": split,
            "annotation_index": segment.index,
            "frame_start": segment.start,
            "frame_end": segment.end,
            "paper_label": label,
            "camera_source": camera.source,
            "env_action_layout": ENV_ACTION_LAYOUT,
            "initial_robot_obs": frames[0].robot_obs.tolist(),
            "initial_scene_obs": frames[0].scene_obs.tolist(),
        },
    )  # fmt: skip


def convert_calvin(
    src: str | os.PathLike,
    out_store: "str | os.PathLike | EpisodeStore",
    *,
    tasks: Sequence[str] = PAPER_TASKS,
    demos_per_task: int | None = 150,
    split: str = "training",
    append: bool = False,
) -> ConversionSummary:
    """Convert CALVIN language segments into dense episodes.

    Args:
        src: the data set root (``task_D_D/`` etc.) or one split folder.
        out_store: the store to write (created unless ``append``).
        tasks: the paper's labels (default: its six tasks) or CALVIN ids.
        demos_per_task: keep the first N segments of each task (file order;
            the paper: 150); ``None`` keeps all.
        split: ``"training"`` or ``"validation"``.
        append: add to an existing store.

    Returns:
        what was written; a task with fewer segments than asked is reported
        in ``warnings``.
    """
    from patchalign.data import Episode

    if demos_per_task is not None and demos_per_task < 1:
        raise InvalidInputError(f"demos_per_task must be >= 1 or None, got {demos_per_task}")
    wanted = resolve_tasks(tasks)
    split_dir = _split_dir(Path(src), split)
    camera = load_static_camera(split_dir)
    segments = read_language_segments(split_dir)
    ranges = _recording_ranges(split_dir)
    chosen: dict[str, list[LanguageSegment]] = {task: [] for task in wanted}
    for segment in segments:
        bucket = chosen.get(segment.task)
        if bucket is not None and (demos_per_task is None or len(bucket) < demos_per_task):
            bucket.append(segment)
    store = open_output_store(
        out_store,
        append=append,
        metadata={"source": "calvin", "split": split, "tasks": dict(wanted), "camera_source": camera.source},
    )
    summary = ConversionSummary(store_path=store.path)
    for task, bucket in chosen.items():
        if demos_per_task is not None and len(bucket) < demos_per_task:
            message = f"CALVIN task {task}: {len(bucket)} segments in {split_dir}, fewer than the {demos_per_task} asked"
            logger.warning(message)
            summary.warnings.append(message)
        for segment in bucket:
            store.write_episode(_segment_episode(split_dir, segment, camera, ranges, wanted[task], split, Episode))
            summary.count(task)
        logger.info("converted CALVIN %s: %d segments", task, len(bucket))
    return summary


def instructions_of_store_tasks(store: "EpisodeStore") -> Mapping[str, list[str]]:
    """Instructions seen in a converted store, per task (for evaluation prompts)."""
    out: dict[str, list[str]] = {}
    for i in range(len(store)):
        meta = store.episode_meta(i)
        texts = out.setdefault(meta.task, [])
        if meta.instruction not in texts:
            texts.append(meta.instruction)
    return out
