"""Offscreen RGB-D rendering of MuJoCo cameras in the OpenCV camera convention.

The policy consumes per-pixel world point clouds (method.md: the 3D scene
tokens are lifted from RGB-D), so a MuJoCo benchmark must give, for each
camera and frame, an RGB image, a metric depth image and a pinhole camera
that back-projects that depth exactly. This module does that for any MuJoCo
model; the Meta-World environment (:mod:`patchalign.envs.metaworld.env`) is
its user.

Choices, and why:

- One render pass gives both colour and depth (``mjr_readPixels`` reads the
  two buffers of the same frame). ``mujoco.Renderer`` needs a second pass
  for depth; reading both at once halves the cost of a frame.
- The depth buffer is read in reversed-z mode (``mjDEPTH_ZEROFAR``, the
  mode ``mujoco.Renderer`` uses too), which keeps float32 precision over the
  whole range; :func:`_zbuffer_to_depth` undoes the projection in float64.
  Pixels that hit nothing (the far plane) get depth 0, which the contracts
  call invalid.
- "fast" quality switches off what costs time and is no use for learning:
  shadows (a 4096² shadow map by default in Meta-World), reflections and
  multisampling. "default" keeps the model's own settings.
- MuJoCo cameras look down their -z axis with y up; OpenCV cameras look down
  +z with y down, so the OpenCV camera-to-world rotation is the MuJoCo one
  times diag(1, -1, -1). Images are returned top row first.
- Some cameras are mounted upside down (in Meta-World ``corner``..``corner4``:
  their image "down" direction points up in the world). With ``upright`` a
  camera like that has its images rotated by 180° and its pinhole model
  rotated with them (:func:`rotate_camera_180`), so colour, depth,
  intrinsics and extrinsics stay one consistent camera.

- A camera can be moved (:class:`CameraPlacement`: a new position, optionally
  a look-at point and field of view) by writing the model's own camera
  parameters before kinematics run, rather than by rendering a free camera:
  then rendering, :func:`camera_intrinsics` and :func:`camera_to_world_opencv`
  read one and the same camera.

``MUJOCO_GL`` is read by MuJoCo once, when it is first imported. Call
:func:`ensure_gl_backend` before importing ``mujoco`` (or anything that
imports it, like ``metaworld``).
"""

from __future__ import annotations

import atexit
import logging
import os
import sys
import weakref
from dataclasses import dataclass
from typing import Any, Literal, Sequence

import numpy as np

logger = logging.getLogger(__name__)

RenderQuality = Literal["fast", "default"]

GL_BACKEND_HELP = (
    "Set MUJOCO_GL before Python imports mujoco: MUJOCO_GL=egl (headless, works with the "
    "GPU or Mesa's software EGL), MUJOCO_GL=osmesa (software; on Debian/Ubuntu needs "
    "`apt-get install libosmesa6`), or MUJOCO_GL=glfw (needs a display, e.g. DISPLAY=:0 or xvfb-run)."
)

# Renderers still open; closed at exit while EGL is still alive, since freeing
# a context from a finaliser during interpreter shutdown prints EGL errors.
_OPEN_RENDERERS: "weakref.WeakSet[RgbdRenderer]" = weakref.WeakSet()
_EXIT_HOOK_REGISTERED = False

# MuJoCo camera axes (x right, y up, looking down -z) -> OpenCV (x right, y down, +z forward).
_MUJOCO_TO_OPENCV = np.diag([1.0, -1.0, -1.0])


def ensure_gl_backend() -> str:
    """Choose ``MUJOCO_GL=egl`` when it is unset and there is no display.

    Must run before ``mujoco`` is first imported to have an effect; when
    mujoco is already imported the backend it chose is returned unchanged.

    Returns:
        The backend name MuJoCo uses (or will use), e.g. ``"egl"``; ``""`` =
        MuJoCo's default (glfw).
    """
    mujoco_gl = sys.modules.get("mujoco.gl_context")
    if mujoco_gl is not None:
        return str(getattr(mujoco_gl, "_MUJOCO_GL", os.environ.get("MUJOCO_GL", "")))
    has_display = bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    if "MUJOCO_GL" not in os.environ and not has_display and sys.platform.startswith("linux"):
        os.environ["MUJOCO_GL"] = "egl"
        logger.debug("MUJOCO_GL was unset and there is no display: using egl")
    return os.environ.get("MUJOCO_GL", "")


# ---------------------------------------------------------------- settings
@dataclass(frozen=True)
class RenderSettings:
    """How a frame is rendered.

    Attributes:
        shadows: draw shadows (needs a shadow map pass per light).
        reflections: draw reflective surfaces (an extra pass).
        multisamples: anti-aliasing samples of the offscreen buffer (0 = off).
        shadow_map_size: side of the shadow map texture in pixels; ``None``
            keeps the model's value.
    """

    shadows: bool
    reflections: bool
    multisamples: int | None
    shadow_map_size: int | None

    @classmethod
    def from_quality(cls, quality: str) -> "RenderSettings":
        """``"fast"``: shadows, reflections and multisampling off;
        ``"default"``: the model's own settings."""
        if quality == "fast":
            return cls(shadows=False, reflections=False, multisamples=0, shadow_map_size=0)
        if quality == "default":
            return cls(shadows=True, reflections=True, multisamples=None, shadow_map_size=None)
        raise ValueError(f"render quality must be 'fast' or 'default', got {quality!r}")


# ----------------------------------------------------------------- cameras
def camera_id(model: Any, name: str) -> int:
    """Index of the camera called ``name`` in a ``mujoco.MjModel``.

    Raises:
        ValueError: naming the cameras the model has.
    """
    names = [model.camera(i).name for i in range(model.ncam)]
    if name not in names:
        raise ValueError(f"unknown camera {name!r}; this model has cameras {names}")
    return names.index(name)


@dataclass(frozen=True)
class CameraPlacement:
    """A camera of a model moved to another pose (and optionally another field of view).

    Applied to the ``MjModel`` itself (:func:`apply_camera_placement`), so the
    renderer, :func:`camera_intrinsics` and :func:`camera_to_world_opencv`
    all read the moved camera: colour, depth and the pinhole model cannot
    disagree.

    Attributes:
        base: name of the model's camera that is moved. It must be a fixed
            camera of the world body, so that ``position`` is in world metres.
        position: ``(3,)`` optical centre in world metres.
        look_at: ``(3,)`` world point the optical axis goes through, with the
            image's up direction in the vertical plane of that axis (upright
            image); ``None`` keeps the base camera's orientation.
        fovy: vertical field of view in degrees; ``None`` keeps the base
            camera's.
    """

    base: str
    position: tuple[float, float, float]
    look_at: tuple[float, float, float] | None = None
    fovy: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.base, str) or not self.base:
            raise ValueError(f"CameraPlacement.base must be a camera name, got {self.base!r}")
        position = _finite_triple(self.position, "CameraPlacement.position")
        object.__setattr__(self, "position", position)
        if self.look_at is not None:
            look_at = _finite_triple(self.look_at, "CameraPlacement.look_at")
            axis = np.subtract(look_at, position)
            if np.linalg.norm(axis) < 1e-6:
                raise ValueError("CameraPlacement.look_at must differ from its position")
            if np.linalg.norm(axis[:2]) < 1e-6 * np.linalg.norm(axis):
                # The image's up direction is undefined when looking straight up or down.
                raise ValueError("CameraPlacement.look_at must not lie straight above or below its position")
            object.__setattr__(self, "look_at", look_at)
        if self.fovy is not None:
            fovy = float(self.fovy)
            if not 0.0 < fovy < 180.0:
                raise ValueError(f"CameraPlacement.fovy must be in (0, 180) degrees, got {self.fovy!r}")
            object.__setattr__(self, "fovy", fovy)


def _finite_triple(value: Any, name: str) -> tuple[float, float, float]:
    try:
        triple = tuple(float(v) for v in value)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be 3 numbers (x, y, z), got {value!r}") from err
    if len(triple) != 3 or not all(np.isfinite(triple)):
        raise ValueError(f"{name} must be 3 finite numbers (x, y, z), got {value!r}")
    return triple  # type: ignore[return-value]


def look_at_quaternion(position: Sequence[float], target: Sequence[float]) -> np.ndarray:
    """MuJoCo camera orientation that looks from ``position`` at ``target``, image upright.

    A MuJoCo camera looks down its -z axis with y up; the x axis is kept
    horizontal so the world's up direction is up in the image.

    Returns:
        ``(4,)`` float64 unit quaternion (w, x, y, z), MuJoCo's order.
    """
    forward = np.subtract(target, position).astype(np.float64)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    rotation = np.stack([right, up, -forward], axis=1)  # columns: camera x, y, z in world
    return _matrix_to_quaternion_wxyz(rotation)


def _matrix_to_quaternion_wxyz(rotation: np.ndarray) -> np.ndarray:
    import mujoco

    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rotation, dtype=np.float64).reshape(-1))
    return quat / np.linalg.norm(quat)


def apply_camera_placement(model: Any, placement: CameraPlacement) -> int:
    """Move a camera of ``model`` in place; kinematics (``mj_forward``) must run after it.

    Args:
        model: ``mujoco.MjModel``; its ``cam_pos`` (and ``cam_quat``,
            ``cam_fovy`` where the placement sets them) are overwritten.
        placement: where the camera goes.

    Returns:
        The index of the moved camera.

    Raises:
        ValueError: when the base camera is unknown, not on the world body, or
            not a fixed camera (its pose would then not be the placement's).
    """
    import mujoco

    index = camera_id(model, placement.base)
    if int(model.cam_bodyid[index]) != 0 or int(model.cam_mode[index]) != int(mujoco.mjtCamLight.mjCAMLIGHT_FIXED):
        raise ValueError(
            f"camera {placement.base!r} is attached to body {model.body(int(model.cam_bodyid[index])).name!r} "
            f"with mode {int(model.cam_mode[index])}; only fixed cameras of the world body can be placed in world coordinates"
        )
    model.cam_pos[index] = placement.position
    if placement.look_at is not None:
        model.cam_quat[index] = look_at_quaternion(placement.position, placement.look_at)
    if placement.fovy is not None:
        model.cam_fovy[index] = placement.fovy
    return index


def camera_to_world_opencv(data: Any, cam_id: int) -> np.ndarray:
    """OpenCV camera-to-world pose of a MuJoCo camera at the current state.

    Args:
        data: ``mujoco.MjData`` after kinematics were computed (``mj_forward``).
        cam_id: camera index.

    Returns:
        ``(4, 4)`` float64 rigid transform; columns 0-2 of the rotation are the
        camera's x (right), y (down) and z (forward) axes in world coordinates,
        column 3 the optical centre in metres.
    """
    pose = np.eye(4)
    pose[:3, :3] = np.asarray(data.cam_xmat[cam_id], dtype=np.float64).reshape(3, 3) @ _MUJOCO_TO_OPENCV
    pose[:3, 3] = data.cam_xpos[cam_id]
    return pose


def camera_intrinsics(model: Any, cam_id: int, height: int, width: int) -> np.ndarray:
    """Pinhole matrix of a MuJoCo camera rendered at ``height x width``.

    MuJoCo's ``fovy`` is the vertical field of view and pixels are square.

    Returns:
        ``(3, 3)`` float64 ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels.

    Raises:
        NotImplementedError: for cameras defined by a sensor size (MuJoCo's
            ``sensorsize``/``focal`` attributes) or orthographic cameras.
    """
    import torch

    from patchalign.geometry import intrinsics_from_fovy

    if np.any(np.asarray(model.cam_sensorsize[cam_id]) != 0):
        raise NotImplementedError(
            f"camera {model.camera(cam_id).name!r} is defined by a sensor size, not fovy; not supported"
        )
    if getattr(model, "cam_orthographic", None) is not None and int(model.cam_orthographic[cam_id]):
        raise NotImplementedError(f"camera {model.camera(cam_id).name!r} is orthographic; not supported")
    intrinsics = intrinsics_from_fovy(float(model.cam_fovy[cam_id]), int(width), int(height), dtype=torch.float64)
    return intrinsics.numpy()


def is_upside_down(camera_to_world: np.ndarray) -> bool:
    """Whether a camera's image "down" direction points up in the world.

    Args:
        camera_to_world: ``(4, 4)`` OpenCV camera-to-world pose (world z up).

    Returns:
        True when the image of this camera shows the world upside down
        (the camera's +y axis has a positive world z component).
    """
    return bool(camera_to_world[2, 1] > 0.0)


def rotate_camera_180(
    intrinsics: np.ndarray, camera_to_world: np.ndarray, height: int, width: int
) -> tuple[np.ndarray, np.ndarray]:
    """The pinhole camera of an image rotated by 180° (``image[::-1, ::-1]``).

    A pixel (u, v) of the original image moves to (W-1-u, H-1-v), which is
    the original camera turned by 180° about its optical axis with the
    principal point mirrored.

    Args:
        intrinsics: ``(3, 3)`` pinhole matrix (pixels, pixel centres at integers).
        camera_to_world: ``(4, 4)`` OpenCV camera-to-world pose.
        height, width: image size in pixels.

    Returns:
        ``(intrinsics (3, 3), camera_to_world (4, 4))`` of the rotated image.
    """
    new_intrinsics = np.array(intrinsics, dtype=np.float64, copy=True)
    new_intrinsics[0, 2] = (width - 1) - intrinsics[0, 2]
    new_intrinsics[1, 2] = (height - 1) - intrinsics[1, 2]
    new_pose = np.asarray(camera_to_world, dtype=np.float64) @ np.diag([-1.0, -1.0, 1.0, 1.0])
    return new_intrinsics, new_pose


# ---------------------------------------------------------------- renderer
class RgbdRenderer:
    """Renders colour and metric depth of MuJoCo cameras in one pass.

    The renderer owns an OpenGL context and changes the model's visual
    quality settings (``model.vis.quality``, offscreen buffer size) to those
    asked for; use one renderer per model.

    Args:
        model: ``mujoco.MjModel``.
        height, width: image size in pixels.
        settings: what to draw (see :class:`RenderSettings`).

    Raises:
        RuntimeError: when no OpenGL context can be made, naming the
            ``MUJOCO_GL`` backends to try.
    """

    def __init__(self, model: Any, height: int, width: int, *, settings: RenderSettings) -> None:
        import mujoco

        from patchalign.envs.gl_order import import_policy_stack

        import_policy_stack()  # before this process's first GL context (see patchalign.envs.gl_order)

        if height < 1 or width < 1:
            raise ValueError(f"image size must be positive, got height={height}, width={width}")
        self._mujoco = mujoco
        self._model = model
        self.height = int(height)
        self.width = int(width)
        self.settings = settings
        self._apply_model_settings()
        self._context = None
        try:
            self._context = mujoco.GLContext(self.width, self.height)
            self._context.make_current()
            self._mjr = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        except Exception as err:  # the GL backends raise many different types
            self.close()
            raise RuntimeError(_gl_failure_message(err)) from err
        _track_open_renderer(self)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._mjr)
        # Reversed z keeps float32 depth precise far from the camera.
        self._mjr.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(model, maxgeom=10_000)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = settings.shadows
        self._scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = settings.reflections
        self._option = mujoco.MjvOption()
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._rect = mujoco.MjrRect(0, 0, self.width, self.height)
        self._rgb = np.empty((self.height, self.width, 3), dtype=np.uint8)
        self._zbuffer = np.empty((self.height, self.width), dtype=np.float32)
        extent = float(model.stat.extent)
        self._near = float(model.vis.map.znear) * extent
        self._far = float(model.vis.map.zfar) * extent

    def _apply_model_settings(self) -> None:
        quality = self._model.vis.quality
        if self.settings.multisamples is not None:
            quality.offsamples = self.settings.multisamples
        if self.settings.shadow_map_size is not None:
            quality.shadowsize = self.settings.shadow_map_size
        # The offscreen framebuffer must be at least as large as the image.
        vis_global = self._model.vis.global_
        vis_global.offwidth = max(int(vis_global.offwidth), self.width)
        vis_global.offheight = max(int(vis_global.offheight), self.height)

    def render(self, data: Any, cam_id: int) -> tuple[np.ndarray, np.ndarray]:
        """Render one camera at the current state of ``data``.

        Args:
            data: ``mujoco.MjData`` (kinematics up to date).
            cam_id: camera index.

        Returns:
            ``rgb (H, W, 3)`` uint8 and ``depth (H, W)`` float32 metres along
            the optical axis, 0 where nothing was hit; both top row first,
            as the MuJoCo camera sees them (not rotated).
        """
        if self._context is None:
            raise RuntimeError("render called after close()")
        mujoco = self._mujoco
        self._context.make_current()
        self._camera.fixedcamid = int(cam_id)
        mujoco.mjv_updateScene(
            self._model, data, self._option, None, self._camera, mujoco.mjtCatBit.mjCAT_ALL, self._scene
        )
        mujoco.mjr_render(self._rect, self._scene, self._mjr)
        mujoco.mjr_readPixels(self._rgb, self._zbuffer, self._rect, self._mjr)
        # OpenGL reads the bottom row first.
        rgb = self._rgb[::-1].copy()
        depth = _zbuffer_to_depth(self._zbuffer[::-1], self._near, self._far)
        return rgb, depth

    def close(self) -> None:
        """Free the OpenGL context (idempotent)."""
        context, self._context = getattr(self, "_context", None), None
        _OPEN_RENDERERS.discard(self)
        if context is not None:
            # The MuJoCo render context lives in the GL context: free it first.
            mjr = getattr(self, "_mjr", None)
            if mjr is not None:
                try:
                    context.make_current()
                    mjr.free()
                except Exception:  # noqa: BLE001
                    logger.debug("freeing the MuJoCo render context failed", exc_info=True)
                self._mjr = None
            try:
                context.free()
            except Exception:  # noqa: BLE001 - freeing at interpreter exit may fail harmlessly
                logger.debug("freeing the GL context failed", exc_info=True)

    def __enter__(self) -> "RgbdRenderer":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _track_open_renderer(renderer: "RgbdRenderer") -> None:
    """Remember an open renderer so that it is closed at exit.

    The hook is registered after mujoco's EGL module registered its own
    (which terminates the display): exit hooks run last-in first-out, so the
    contexts are freed while the display still exists.
    """
    global _EXIT_HOOK_REGISTERED
    if not _EXIT_HOOK_REGISTERED:
        atexit.register(_close_open_renderers)
        _EXIT_HOOK_REGISTERED = True
    _OPEN_RENDERERS.add(renderer)


def _close_open_renderers() -> None:
    for renderer in list(_OPEN_RENDERERS):
        renderer.close()


def _gl_failure_message(err: BaseException) -> str:
    """Why no OpenGL context could be made, and what to try."""
    import mujoco.gl_context

    used = getattr(mujoco.gl_context, "_MUJOCO_GL", None)
    now = os.environ.get("MUJOCO_GL")
    message = f"MuJoCo could not create an OpenGL context with MUJOCO_GL={used or '<unset: glfw>'} ({err!r}). "
    if now is not None and used is not None and now.lower().strip() != used:
        message += (
            f"MUJOCO_GL is {now!r} now, but mujoco was imported before it was set and keeps the value it read "
            "then; set it before anything imports mujoco. "
        )
    return message + GL_BACKEND_HELP


def _zbuffer_to_depth(zbuffer: np.ndarray, near: float, far: float) -> np.ndarray:
    """Metric depth from a reversed-z buffer (1 at the near plane, 0 at the far plane).

    The perspective projection maps depth d to z = n (f - d) / (d (f - n));
    solving for d gives d = f n / (z (f - n) + n).

    Args:
        zbuffer: ``(H, W)`` values in [0, 1].
        near, far: clipping distances in metres.

    Returns:
        ``(H, W)`` float32 depth in metres; 0 where the far plane was hit.
    """
    z = zbuffer.astype(np.float64)
    depth = (far * near) / (z * (far - near) + near)
    # Pixels on (or within float32 noise of) the far plane saw nothing.
    depth[depth >= 0.99 * far] = 0.0
    return depth.astype(np.float32)
