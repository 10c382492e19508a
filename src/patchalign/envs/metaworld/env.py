"""A seeded Meta-World v3 environment that observes the canonical per-frame dict.

Everything the policy and the data pipeline need from Meta-World goes
through :class:`MetaWorldEnv`: reproducible object and goal positions per
episode, RGB and metric depth from named cameras, the world point cloud
cropped to the table workspace, the end-effector state in patchalign's
8-d layout, and the pinhole cameras in the OpenCV convention
(docs/contracts.md).

Facts about Meta-World this relies on (checked on metaworld 3.1.1, see
formats.md):

- ``reset(seed=...)`` of the Meta-World env is ignored, and its goal-observable
  classes return the same object/goal layout on every reset ("frozen random
  vector"). We switch the freezing off and draw the layout from the env's own
  seeded generator (``env.seed(s)``), so an episode is a function of its seed.
- Actions are 4 values in [-1, 1]: the hand target (a mocap body) moves by
  0.01 m per unit and step along x, y, z; the 4th drives both fingers
  (+1 close, -1 open; the fingers are position servos, so any value <= 0 opens
  fully and any value > 0 closes, with a force growing with the value).
- The state observation's first 3 values are the hand body; the point
  between the fingers (``tcp_center``) is about 4.5 cm lower. The proprio
  state uses the tool-centre point, since that is what touches objects.

Proprio layout (8,): tool-centre point xyz (m, world), the hand body's
orientation as a unit quaternion xyzw (MuJoCo stores wxyz; converted
explicitly, sign chosen so w >= 0), and the gripper openness
``clip((gap - 0.0297) / (0.100 - 0.0297), 0, 1)`` where ``gap`` is the
distance between the two claw bodies in metres: 0.100 m when open and
0.0297 m when closed on nothing (measured). Closed on an object the openness
lies in between (0.2-0.5 for the objects of the 11 medium tasks).
"""

from __future__ import annotations

import contextlib
import logging
from dataclasses import dataclass
from typing import Any, Iterator, Sequence

import numpy as np

from patchalign.envs.metaworld.defaults import DEFAULT_CAMERAS, DEFAULT_IMAGE_SIZE
from patchalign.envs.metaworld._deps import import_metaworld
from patchalign.envs.metaworld.tasks import CAMERA_PLACEMENTS, DEFAULT_WORKSPACE, instruction_for, validate_task
from patchalign.errors import InvalidInputError
from patchalign.envs.rendering import (
    RenderSettings,
    RgbdRenderer,
    apply_camera_placement,
    camera_id,
    camera_intrinsics,
    camera_to_world_opencv,
    is_upside_down,
    rotate_camera_180,
)
from patchalign.geometry import WorkspaceBounds

logger = logging.getLogger(__name__)

# Meta-World's own episode limit (max_path_length); stepping past it raises.
MAX_EPISODE_STEPS = 500
# Metres the hand target moves per action unit and step (Meta-World's action_scale).
ACTION_SCALE = 0.01
PROPRIO_DIM = 8
# Distance between the claw bodies (m) fully open and fully closed on nothing.
CLAW_GAP_OPEN = 0.100
CLAW_GAP_CLOSED = 0.0297


@dataclass(frozen=True)
class _Camera:
    """One rendered camera: its MuJoCo index, pinhole matrix, and whether
    its images are turned by 180° to be upright."""

    name: str
    index: int
    intrinsics: np.ndarray  # (3, 3), of the image as returned (after any rotation)
    rotated: bool


def openness_from_claw_gap(gap: float) -> float:
    """Gripper openness in [0, 1] from the claw distance in metres (1 = fully open)."""
    return float(np.clip((gap - CLAW_GAP_CLOSED) / (CLAW_GAP_OPEN - CLAW_GAP_CLOSED), 0.0, 1.0))


def hand_quaternion_xyzw(quat_wxyz: np.ndarray) -> np.ndarray:
    """The hand's orientation in patchalign's order from MuJoCo's ``xquat``.

    Args:
        quat_wxyz: ``(4,)`` quaternion as MuJoCo stores it (w, x, y, z).

    Returns:
        ``(4,)`` float64 unit quaternion (x, y, z, w) with w >= 0 (q and -q are
        one rotation; fixing the sign keeps a constant orientation constant).
    """
    import torch

    from patchalign.geometry import normalize_quaternion, reorder_quaternion, standardize_quaternion

    with _torch_single_thread():
        q = torch.as_tensor(np.asarray(quat_wxyz, dtype=np.float64))
        xyzw = reorder_quaternion(normalize_quaternion(q), src="wxyz", dst="xyzw")
        return standardize_quaternion(xyzw, order="xyzw").numpy()


def _image_size(image_size: int | Sequence[int]) -> tuple[int, int]:
    if isinstance(image_size, (int, np.integer)):
        height = width = int(image_size)
    else:
        if len(image_size) != 2:
            raise InvalidInputError(f"image_size must be an int or (height, width), got {image_size!r}")
        height, width = (int(v) for v in image_size)
    if height < 8 or width < 8:
        raise InvalidInputError(f"image_size must be at least 8 pixels, got {(height, width)}")
    return height, width


class MetaWorldEnv:
    """One Meta-World v3 task with seeded episodes and RGB-D camera observations.

    Args:
        task: a v3 task name, e.g. ``"pick-place-v3"``.
        seed: seed of the first episode; ``reset(seed=s)`` reseeds explicitly,
            ``reset()`` continues the env's own random stream.
        cameras: camera names: the model's (``topview``, ``corner``,
            ``corner2``, ``corner3``, ``corner4``, ``behindGripper``,
            ``gripperPOV``) or a named placement of
            :data:`~.tasks.CAMERA_PLACEMENTS` (e.g. ``corner2_dp3``), which
            moves its base camera in this env's model. Two names may not
            share one model camera.
        image_size: ``H = W`` or ``(H, W)`` in pixels.
        render_quality: ``"fast"`` (no shadows, reflections, multisampling) or
            ``"default"`` (the model's settings; about 10x slower on a CPU).
        workspace: crop box of the point cloud; points outside become NaN
            (:data:`~.tasks.ABOVE_TABLE_WORKSPACE` leaves the table plane out).
        upright: rotate the images of upside-down cameras by 180° (and their
            camera model with them).
        render: when False, observations hold only ``proprio`` (fast expert
            runs; no OpenGL context is made).
        max_steps: truncate episodes after this many steps (<= 500).

    Observation dict (``ncam`` cameras, ``H x W`` pixels):
        ``rgb (ncam, 3, H, W)`` uint8; ``depth (ncam, H, W)`` float32 metres
        along the optical axis, 0 = nothing hit; ``pcd (ncam, 3, H, W)``
        float32 world xyz in metres, NaN where depth is invalid or the point
        lies outside ``workspace``; ``proprio (8,)`` float32 (module
        docstring); ``intrinsics (ncam, 3, 3)`` and ``extrinsics (ncam, 4, 4)``
        float32, OpenCV camera-to-world.
    """

    def __init__(
        self,
        task: str,
        *,
        seed: int = 0,
        cameras: Sequence[str] = DEFAULT_CAMERAS,
        image_size: int | Sequence[int] = DEFAULT_IMAGE_SIZE,
        render_quality: str = "fast",
        workspace: WorkspaceBounds | None = DEFAULT_WORKSPACE,
        upright: bool = True,
        render: bool = True,
        max_steps: int = MAX_EPISODE_STEPS,
    ) -> None:
        self.task = validate_task(task)
        self.instruction = instruction_for(task)
        _check_seed(seed)
        if not 1 <= max_steps <= MAX_EPISODE_STEPS:
            raise InvalidInputError(f"max_steps must be in [1, {MAX_EPISODE_STEPS}] (Meta-World's limit), got "
                                    f"{max_steps}")
        if isinstance(cameras, str):
            cameras = (cameras,)
        if render and not cameras:
            raise ValueError("at least one camera is needed when render=True")
        if len(set(cameras)) != len(cameras):
            raise ValueError(f"camera names must be unique, got {list(cameras)}")
        _check_distinct_model_cameras(cameras)
        self.camera_names = list(cameras) if render else []
        self.height, self.width = _image_size(image_size)
        self.render_quality = render_quality
        settings = RenderSettings.from_quality(render_quality)
        self.workspace = workspace
        self.max_steps = int(max_steps)
        self.steps = 0
        self.episode_seed: int | None = None
        self._seed = int(seed)
        self._reset_called = False

        self._mujoco, self._raw = _make_raw_env(task, seed)
        self._renderer: RgbdRenderer | None = None
        self._cameras: list[_Camera] = []
        self._state_obs: np.ndarray | None = None
        self._tcp_offset: np.ndarray | None = None
        self._last_info: dict[str, Any] = {}
        if render:
            try:
                self._renderer = RgbdRenderer(self._raw.model, self.height, self.width, settings=settings)
                self._cameras = [self._make_camera(name, upright) for name in self.camera_names]
            except Exception:
                self.close()
                raise

    # ------------------------------------------------------------ set-up
    def _make_camera(self, name: str, upright: bool) -> _Camera:
        model = self._raw.model
        placement = CAMERA_PLACEMENTS.get(name)
        if placement is not None:
            # Moved in the model, before kinematics and intrinsics are read, so
            # the renderer, intrinsics and extrinsics all see the placed camera.
            index = apply_camera_placement(model, placement)
        else:
            index = _model_camera_id(model, name)
        intrinsics = camera_intrinsics(model, index, self.height, self.width)
        self._mujoco.mj_forward(model, self._raw.data)
        # Decided once per camera so a moving camera never flips mid-episode.
        rotated = upright and is_upside_down(camera_to_world_opencv(self._raw.data, index))
        if rotated:
            intrinsics, _ = rotate_camera_180(intrinsics, np.eye(4), self.height, self.width)
        return _Camera(name=name, index=index, intrinsics=intrinsics, rotated=rotated)

    # ------------------------------------------------------------ episodes
    def reset(self, seed: int | None = None) -> dict[str, np.ndarray]:
        """Start an episode.

        Args:
            seed: the episode's seed; object and goal positions are a function
                of it. ``None``: the first reset uses the constructor's seed,
                later ones continue the env's random stream.

        Returns:
            The first observation dict.
        """
        if seed is None and not self._reset_called:
            seed = self._seed
        if seed is not None:
            _check_seed(seed)
            # The env's own generator draws the object/goal layout (see module docstring).
            self._raw.seed(int(seed))
        self.episode_seed = None if seed is None else int(seed)
        self._reset_called = True
        state, _ = self._raw.reset()
        # Kinematics (camera poses, finger positions) of the state reset left behind.
        self._mujoco.mj_forward(self._raw.model, self._raw.data)
        self._state_obs = np.asarray(state, dtype=np.float64)
        hand = np.asarray(self._raw.data.body("hand").xpos, dtype=np.float64)
        self._tcp_offset = self.tcp_position - hand
        self.steps = 0
        self._last_info = {}
        return self.observe()

    def step(self, action: np.ndarray, *, render: bool = True) -> tuple[dict[str, np.ndarray], float, bool, bool]:
        """Apply one 4-d action (xyz deltas in units of 0.01 m, gripper +1 close / -1 open).

        Args:
            action: ``(4,)`` values, clipped to [-1, 1].
            render: when False the returned observation holds only
                ``proprio`` (rendering is most of the cost of a step; a
                rollout renders only the frames its policy looks at).

        Returns:
            ``(obs, reward, success, truncated)``: ``success`` is Meta-World's
            ``info["success"]`` at this step, ``truncated`` is True once
            ``max_steps`` steps were taken. The raw info is in
            :attr:`last_info`.

        Raises:
            ValueError: for an action that is not 4 finite numbers.
            RuntimeError: when stepping before ``reset`` or past ``max_steps``.
        """
        act = np.asarray(action, dtype=np.float64)
        if act.shape != (4,):
            raise ValueError(f"expected a (4,) action [dx, dy, dz, gripper], got shape {act.shape}")
        if not np.isfinite(act).all():
            raise ValueError(f"action has non-finite values: {act}")
        if not self._reset_called or self._state_obs is None:
            raise RuntimeError("call reset() before step()")
        if self.steps >= self.max_steps:
            raise RuntimeError(f"the episode ended after {self.max_steps} steps; call reset()")
        state, reward, _, _, info = self._raw.step(np.clip(act, -1.0, 1.0).astype(np.float32))
        self._state_obs = np.asarray(state, dtype=np.float64)
        self._last_info = dict(info)
        self.steps += 1
        truncated = self.steps >= self.max_steps
        obs = self.observe() if render else {"proprio": self.proprio()}
        return obs, float(reward), bool(info["success"]), truncated

    # ------------------------------------------------------------ state
    @property
    def raw(self) -> Any:
        """The wrapped metaworld env (``SawyerXYZEnv``)."""
        return self._raw

    @property
    def last_info(self) -> dict[str, Any]:
        """Meta-World's info dict of the last step."""
        return self._last_info

    @property
    def state_observation(self) -> np.ndarray:
        """The 39-d Meta-World state (hand, objects, goal): what the scripted experts read."""
        if self._state_obs is None:
            raise RuntimeError("call reset() first")
        return self._state_obs.copy()

    @property
    def tcp_position(self) -> np.ndarray:
        """``(3,)`` world position of the point between the fingers (m)."""
        return np.asarray(self._raw.tcp_center, dtype=np.float64).copy()

    @property
    def tcp_setpoint(self) -> np.ndarray:
        """``(3,)`` where the tool-centre point is being pulled to (m).

        The hand follows a mocap target with a lag of centimetres; the
        setpoint is that target shifted by the hand-to-TCP offset of the
        episode's first state (open fingers, at rest). The offset is fixed
        per episode so that the setpoint moves exactly as the mocap target
        does, by ``0.01 m x action`` a step: a pose commanded by an action
        is then reproduced by the controller from the setpoint alone (the
        current offset changes as the fingers close or press on an object).
        Tracking it, not the lagging TCP, keeps a position controller from
        overshooting (see :mod:`.controller`).
        """
        if self._tcp_offset is None:
            raise RuntimeError("call reset() first")
        return np.asarray(self._raw.data.mocap_pos[0], dtype=np.float64) + self._tcp_offset

    def proprio(self) -> np.ndarray:
        """``(8,)`` float32 end-effector state: TCP xyz, hand quaternion xyzw, openness."""
        data = self._raw.data
        quat = hand_quaternion_xyzw(np.asarray(data.body("hand").xquat))
        gap = float(np.linalg.norm(data.body("rightclaw").xpos - data.body("leftclaw").xpos))
        return np.concatenate([self.tcp_position, quat, [openness_from_claw_gap(gap)]]).astype(np.float32)

    def observe(self) -> dict[str, np.ndarray]:
        """The observation dict of the current state (see the class docstring)."""
        obs: dict[str, np.ndarray] = {"proprio": self.proprio()}
        if self._renderer is None:
            return obs
        rgbs, depths, extrinsics = [], [], []
        for cam in self._cameras:
            rgb, depth = self._renderer.render(self._raw.data, cam.index)
            pose = camera_to_world_opencv(self._raw.data, cam.index)
            if cam.rotated:
                rgb, depth = rgb[::-1, ::-1], depth[::-1, ::-1]
                _, pose = rotate_camera_180(cam.intrinsics, pose, self.height, self.width)
            rgbs.append(np.ascontiguousarray(rgb.transpose(2, 0, 1)))
            depths.append(np.ascontiguousarray(depth))
            extrinsics.append(pose)
        obs["rgb"] = np.stack(rgbs)
        obs["depth"] = np.stack(depths).astype(np.float32)
        obs["intrinsics"] = np.stack([cam.intrinsics for cam in self._cameras]).astype(np.float32)
        extrinsics_64 = np.stack(extrinsics)
        obs["extrinsics"] = extrinsics_64.astype(np.float32)
        obs["pcd"] = world_point_cloud(obs["depth"], np.stack([c.intrinsics for c in self._cameras]), extrinsics_64, self.workspace)
        return obs

    # ------------------------------------------------------------ lifetime
    def close(self) -> None:
        """Free the renderer and the simulator (idempotent)."""
        renderer, self._renderer = getattr(self, "_renderer", None), None
        if renderer is not None:
            renderer.close()
        raw = getattr(self, "_raw", None)
        if raw is not None:
            raw.close()

    def __enter__(self) -> "MetaWorldEnv":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def world_point_cloud(
    depth: np.ndarray,
    intrinsics: np.ndarray,
    extrinsics: np.ndarray,
    workspace: WorkspaceBounds | None,
) -> np.ndarray:
    """Back-project depth images to world points and crop them to a workspace.

    Args:
        depth: ``(ncam, H, W)`` metres, <= 0 invalid.
        intrinsics: ``(ncam, 3, 3)`` pinhole matrices.
        extrinsics: ``(ncam, 4, 4)`` OpenCV camera-to-world.
        workspace: crop box, or ``None`` for no crop.

    Returns:
        ``(ncam, 3, H, W)`` float32 world xyz (m); NaN for invalid depth and
        for points outside the workspace.
    """
    import torch

    from patchalign.geometry import depth_to_world

    with _torch_single_thread():
        # float64: float32 matmuls lose about a millimetre at 2 m.
        xyz = depth_to_world(
            torch.from_numpy(np.asarray(depth, dtype=np.float64)),
            torch.from_numpy(np.asarray(intrinsics, dtype=np.float64)),
            torch.from_numpy(np.asarray(extrinsics, dtype=np.float64)),
        )
        if workspace is not None:
            # contains() is False for NaN points, so invalid depth stays NaN.
            inside = workspace.contains(xyz.permute(0, 2, 3, 1))  # (ncam, H, W)
            xyz = torch.where(inside.unsqueeze(1), xyz, torch.full_like(xyz, float("nan")))
        return xyz.to(torch.float32).numpy()


@contextlib.contextmanager
def _torch_single_thread() -> Iterator[None]:
    """Run tiny per-frame tensor maths on one thread.

    One frame is ~16k points: intra-op threads only add hand-off cost, and
    on a loaded machine they spin against other processes (measured on 2
    busy cores: 214 ms per cloud with 2 threads, 6 ms with 1).
    """
    import torch

    threads = torch.get_num_threads()
    if threads == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def _model_camera_id(model: Any, name: str) -> int:
    """Index of a model camera, with the placements named too when the name is unknown."""
    try:
        return camera_id(model, name)
    except ValueError as err:
        raise InvalidInputError(f"{err}, or the placements {sorted(CAMERA_PLACEMENTS)}") from None


def _check_distinct_model_cameras(cameras: Sequence[str]) -> None:
    """Refuse two names that would render one MuJoCo camera (a placement moves its base)."""
    by_model_camera: dict[str, list[str]] = {}
    for name in cameras:
        base = CAMERA_PLACEMENTS[name].base if name in CAMERA_PLACEMENTS else name
        by_model_camera.setdefault(base, []).append(name)
    shared = {base: names for base, names in by_model_camera.items() if len(names) > 1}
    if shared:
        raise ValueError(
            f"cameras {shared} move or use the same model camera; a placement moves its base camera, "
            "so use one name per model camera"
        )


def _check_seed(seed: Any) -> None:
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")


def _make_raw_env(task: str, seed: int) -> tuple[Any, Any]:
    """Build the goal-observable v3 env with per-episode layouts drawn from its own seeded generator.

    Returns:
        ``(mujoco module, env)``.
    """
    metaworld = import_metaworld()
    import mujoco

    classes = metaworld.env_dict.ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE
    key = f"{task}-goal-observable"
    if key not in classes:
        raise InvalidInputError(f"the installed metaworld has no task {task!r} (looked for {key!r})")
    # The class seeds numpy's global generator only around its constructor
    # and restores it, so building an env never changes the caller's randomness.
    env = classes[key](seed=int(seed))
    if not np.isclose(env.action_scale, ACTION_SCALE):
        raise RuntimeError(
            f"this metaworld moves the hand {env.action_scale} m per action unit, patchalign expects {ACTION_SCALE}"
        )
    # Fresh object/goal positions on every reset, drawn from env.np_random
    # (seeded by env.seed) rather than numpy's global generator.
    env._freeze_rand_vec = False
    env.seeded_rand_vec = True
    env.seed(int(seed))
    return mujoco, env
