"""Synthetic RGB-D reaching episodes with exact geometry, for tests and smoke runs.

A scene is a table (the plane z = 0) with a few axis-aligned boxes of
distinct colours, seen by virtual pinhole RGB-D cameras. Images are rendered
by casting one ray per pixel and intersecting it analytically with the table
and the boxes, so the depth (and the point cloud back-projected from it with
:func:`patchalign.geometry.depth_to_world`) is exact: a test can project a
box corner and find the box's surface at that pixel. Rays that miss the table
see the background and get depth 0 (invalid), so the NaN path of the point
cloud is always exercised.

The task is "move the gripper to the <colour> box": the gripper (drawn as a
small dark cube) moves from a random start to a pose just above the target
box's top face, then closes. Keyframes are the frame where the gripper closes
and the last frame. This gives the whole pipeline (store, samplers, policy,
trainer) a benchmark-free task whose answer is known from the scene.
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from patchalign.data.episode import Episode, pcd_from_depth
from patchalign.data.store import EpisodeStore
from patchalign.geometry import depth_to_world, intrinsics_from_fovy

SyntheticMode = Literal["dense", "keyframe"]

# Distinct, saturated colours (RGB uint8); none is close to the table,
# background or gripper colours below.
PALETTE: dict[str, tuple[int, int, int]] = {
    "red": (220, 40, 40),
    "green": (40, 170, 70),
    "blue": (40, 80, 220),
    "yellow": (230, 200, 40),
    "purple": (140, 60, 190),
    "orange": (240, 130, 30),
    "cyan": (40, 200, 210),
    "white": (235, 235, 235),
}
TABLE_COLOURS = ((170, 150, 120), (150, 130, 105))  # 5 cm checker
BACKGROUND_COLOUR = (25, 25, 35)
GRIPPER_COLOUR = (70, 70, 70)
# Brightness of box faces by normal axis (x, y, z): a cheap shading cue.
FACE_SHADE = (0.8, 0.65, 1.0)

TABLE_HALF_EXTENT = (0.45, 0.5)  # m, the table spans |x| <= 0.45, |y| <= 0.5
BOX_AREA_HALF = 0.2  # box centres lie in |x|, |y| <= 0.2
GRIPPER_HALF = 0.015  # m, half side of the gripper marker cube
TARGET_HEIGHT_ABOVE_BOX = 0.06  # m between the box top and the target pose
FOVY_DEG = 40.0

# eye, look-at point (world, m). "front" looks down on the table at ~54 deg;
# the far table edge is inside its view, so the top rows see the background.
CAMERA_PRESETS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "front": ((0.0, -0.6, 0.9), (0.0, 0.05, 0.0)),
    "left": ((-0.65, -0.3, 0.8), (0.0, 0.0, 0.0)),
    "right": ((0.65, -0.3, 0.8), (0.0, 0.0, 0.0)),
    "top": ((0.0, -0.05, 1.2), (0.0, 0.0, 0.0)),
}
DEFAULT_TASKS = ("reach_red", "reach_green", "reach_blue")
_TASK_RE = re.compile(r"^reach_([a-z]+)$")


@dataclass(frozen=True)
class Box:
    """An axis-aligned box standing on the table.

    Attributes:
        colour: a :data:`PALETTE` name.
        center: (x, y) of the footprint centre (m).
        half_size: (hx, hy, hz) half extents (m); the box spans z in [0, 2 hz].
    """

    colour: str
    center: tuple[float, float]
    half_size: tuple[float, float, float]

    @property
    def lower(self) -> np.ndarray:
        return np.array([self.center[0] - self.half_size[0], self.center[1] - self.half_size[1], 0.0])

    @property
    def upper(self) -> np.ndarray:
        return np.array([self.center[0] + self.half_size[0], self.center[1] + self.half_size[1], 2 * self.half_size[2]])

    @property
    def top_center(self) -> np.ndarray:
        return np.array([self.center[0], self.center[1], 2 * self.half_size[2]])

    def to_json(self) -> dict:
        return {"colour": self.colour, "center": list(self.center), "half_size": list(self.half_size)}


# ------------------------------------------------------------------ cameras
def look_at_extrinsics(eye: Sequence[float], target: Sequence[float]) -> np.ndarray:
    """Camera-to-world 4x4 (OpenCV: x right, y down, z forward) looking at ``target``."""
    eye_v = np.asarray(eye, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - eye_v
    forward /= np.linalg.norm(forward)
    up = np.array([0.0, 0.0, 1.0])
    if np.linalg.norm(np.cross(forward, up)) < 1e-6:
        up = np.array([0.0, 1.0, 0.0])  # looking straight down: any horizontal hint
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    extr = np.eye(4)
    extr[:3, 0], extr[:3, 1], extr[:3, 2], extr[:3, 3] = right, down, forward, eye_v
    return extr


def camera_rays(intrinsics: np.ndarray, extrinsics: np.ndarray, size: int) -> np.ndarray:
    """World direction of every pixel's ray, scaled so that depth 1 is one step.

    Derived from ``depth_to_world`` at unit depth, so rendering and
    back-projection share one pixel convention by construction.

    Returns:
        ``(H, W, 3)`` float64 directions d: the point at depth z is eye + z d.
    """
    ones = torch.ones(size, size, dtype=torch.float64)
    at_unit = depth_to_world(ones, torch.from_numpy(intrinsics), torch.from_numpy(extrinsics))
    return at_unit.permute(1, 2, 0).numpy() - extrinsics[:3, 3]


# ---------------------------------------------------------------- rendering
def _ray_boxes(
    eye: np.ndarray, rays: np.ndarray, lower: np.ndarray, upper: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Slab-method intersection of pixel rays with N boxes.

    Args:
        eye: (3,) ray origin; rays: (H, W, 3); lower, upper: (N, 3).

    Returns:
        depth (H, W, N) of the entry point (inf = miss) and the axis (H, W, N)
        of the face hit (0 = x, 1 = y, 2 = z).
    """
    d = np.where(np.abs(rays) < 1e-12, 1e-12, rays)[:, :, None, :]
    t1 = (lower - eye) / d
    t2 = (upper - eye) / d
    near, far = np.minimum(t1, t2), np.maximum(t1, t2)
    t_enter, t_exit = near.max(axis=-1), far.min(axis=-1)
    hit = (t_enter <= t_exit) & (t_enter > 0)
    return np.where(hit, t_enter, np.inf), near.argmax(axis=-1)


def _render_static(eye: np.ndarray, rays: np.ndarray, boxes: Sequence[Box]) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H, W) and colour (H, W, 3) float of table + boxes; depth 0 = background."""
    h, w, _ = rays.shape
    depth = np.full((h, w), np.inf)
    colour = np.empty((h, w, 3))
    colour[:] = BACKGROUND_COLOUR
    # Table plane z = 0 (rays pointing up never reach it).
    with np.errstate(divide="ignore", invalid="ignore"):
        t_table = np.where(rays[..., 2] < 0, -eye[2] / rays[..., 2], np.inf)
    hit_xy = eye[:2] + t_table[..., None] * rays[..., :2]
    on_table = (
        np.isfinite(t_table)
        & (np.abs(hit_xy[..., 0]) <= TABLE_HALF_EXTENT[0])
        & (np.abs(hit_xy[..., 1]) <= TABLE_HALF_EXTENT[1])
    )
    depth = np.where(on_table, t_table, depth)
    checker = (np.floor(hit_xy[..., 0] / 0.05) + np.floor(hit_xy[..., 1] / 0.05)).astype(np.int64) % 2
    table_rgb = np.where(checker[..., None] == 0, TABLE_COLOURS[0], TABLE_COLOURS[1])
    colour = np.where(on_table[..., None], table_rgb, colour)
    if boxes:
        lower = np.stack([b.lower for b in boxes])
        upper = np.stack([b.upper for b in boxes])
        t_box, axis = _ray_boxes(eye, rays, lower, upper)
        nearest = t_box.argmin(axis=-1)
        t_near = np.take_along_axis(t_box, nearest[..., None], axis=-1)[..., 0]
        face = np.take_along_axis(axis, nearest[..., None], axis=-1)[..., 0]
        base = np.asarray([PALETTE[b.colour] for b in boxes], dtype=np.float64)[nearest]
        shaded = base * np.asarray(FACE_SHADE)[face][..., None]
        in_front = t_near < depth
        depth = np.where(in_front, t_near, depth)
        colour = np.where(in_front[..., None], shaded, colour)
    return np.where(np.isfinite(depth), depth, 0.0), colour


def _composite_gripper(
    eye: np.ndarray, rays: np.ndarray, depth: np.ndarray, colour: np.ndarray, tcp: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Draw the gripper marker cube at ``tcp`` over a static render."""
    t_grip, _ = _ray_boxes(eye, rays, (tcp - GRIPPER_HALF)[None], (tcp + GRIPPER_HALF)[None])
    t_grip = t_grip[..., 0]
    in_front = (t_grip < np.where(depth > 0, depth, np.inf))
    return np.where(in_front, t_grip, depth), np.where(in_front[..., None], GRIPPER_COLOUR, colour)


# ------------------------------------------------------------------- scenes
def _place_boxes(rng: np.random.Generator, colours: Sequence[str]) -> list[Box]:
    """Non-overlapping boxes (2 cm clearance) with random sizes and positions."""
    boxes: list[Box] = []
    for colour in colours:
        for _ in range(1000):
            half = (rng.uniform(0.025, 0.04), rng.uniform(0.025, 0.04), rng.uniform(0.02, 0.045))
            center = tuple(rng.uniform(-BOX_AREA_HALF, BOX_AREA_HALF, size=2))
            clear = all(
                abs(center[0] - b.center[0]) > half[0] + b.half_size[0] + 0.02
                or abs(center[1] - b.center[1]) > half[1] + b.half_size[1] + 0.02
                for b in boxes
            )
            if clear:
                boxes.append(Box(colour, (float(center[0]), float(center[1])), tuple(float(v) for v in half)))
                break
        else:
            raise RuntimeError(f"could not place {len(colours)} boxes without overlap")
    return boxes


def target_colour(task: str) -> str:
    """The colour named by a task ``"reach_<colour>"``."""
    match = _TASK_RE.match(task)
    if match is None or match.group(1) not in PALETTE:
        raise ValueError(f"synthetic task must be 'reach_<colour>' with colour in {list(PALETTE)}, got {task!r}")
    return match.group(1)


def _gripper_path(rng: np.random.Generator, target: np.ndarray, num_frames: int) -> np.ndarray:
    """``(T, 8)`` float32 poses: ease from a random start to ``target``, close at T-2."""
    start = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(0.25, 0.35)])
    s = np.clip(np.arange(num_frames) / (num_frames - 2), 0.0, 1.0)
    ease = s * s * (3 - 2 * s)  # smoothstep: starts and stops at rest
    poses = np.empty((num_frames, 8))
    poses[:, :3] = start + ease[:, None] * (target - start)
    # Gripper pointing down (180 deg about x) then yawed by psi about world z:
    # q_yaw * q_down = (cos(psi/2), sin(psi/2), 0, 0) in xyzw.
    psi = rng.uniform(-0.3, 0.3)
    poses[:, 3:7] = [np.cos(psi / 2), np.sin(psi / 2), 0.0, 0.0]
    poses[:, 7] = (np.arange(num_frames) < num_frames - 2).astype(np.float64)
    return poses.astype(np.float32)


def make_synthetic_episode(
    rng: np.random.Generator,
    *,
    task: str = "reach_red",
    image_size: int = 64,
    num_frames: int = 10,
    num_boxes: int = 3,
    mode: SyntheticMode = "dense",
    cameras: Sequence[str] = ("front",),
    include_pcd: bool = True,
    include_depth: bool = True,
    seed: int = 0,
) -> Episode:
    """One reaching episode in a random box scene.

    Args:
        rng: source of all randomness (scene, start pose, yaw).
        task: ``"reach_<colour>"``; the target box has that colour.
        image_size: square image side in pixels.
        num_frames: T of the dense trajectory (>= 3).
        num_boxes: boxes in the scene (target included), distinct colours.
        mode: ``"dense"`` (every frame; action = next frame's pose; keyframes
            = [close frame, last frame]) or ``"keyframe"`` (RLBench-style:
            only the start and the close frame are stored, action = the next
            keyframe's pose, keyframes None).
        cameras: names from :data:`CAMERA_PRESETS`.
        include_pcd, include_depth: which geometry arrays to fill (at least
            one; without pcd the store computes it from depth on load).
        seed: recorded as ``Episode.seed``.

    Returns:
        A validated :class:`Episode`. ``meta`` holds the boxes and the target.
    """
    colour = target_colour(task)
    if num_frames < 3:
        raise ValueError(f"num_frames must be >= 3 (move, close, hold), got {num_frames}")
    if not 1 <= num_boxes <= len(PALETTE):
        raise ValueError(f"num_boxes must be in [1, {len(PALETTE)}], got {num_boxes}")
    if mode not in ("dense", "keyframe"):
        raise ValueError(f"mode must be 'dense' or 'keyframe', got {mode!r}")
    if not (include_pcd or include_depth):
        raise ValueError("include at least one of pcd and depth")
    unknown = [c for c in cameras if c not in CAMERA_PRESETS]
    if unknown or not cameras:
        raise ValueError(f"cameras {unknown or list(cameras)} not available; choose from {list(CAMERA_PRESETS)}")
    others = [c for c in PALETTE if c != colour]
    colours = [colour, *rng.choice(others, size=num_boxes - 1, replace=False).tolist()]
    boxes = _place_boxes(rng, colours)
    target = boxes[0].top_center + np.array([0.0, 0.0, TARGET_HEIGHT_ABOVE_BOX])
    proprio = _gripper_path(rng, target, num_frames)

    if mode == "dense":
        frames = np.arange(num_frames)
        action = np.concatenate([proprio[1:], proprio[-1:]])
        keyframes: np.ndarray | None = np.array([num_frames - 2, num_frames - 1], dtype=np.int64)
    else:
        frames = np.array([0, num_frames - 2])
        action = proprio[[num_frames - 2, num_frames - 1]]
        keyframes = None

    intrinsics = intrinsics_from_fovy(FOVY_DEG, width=image_size, height=image_size, dtype=torch.float64).numpy()
    rgb, depth, extr = _render_frames(proprio[frames, :3], boxes, cameras, intrinsics, image_size)
    env_action = _env_actions(proprio[frames], action)
    intr_all = np.repeat(intrinsics[None], len(cameras), axis=0)
    return Episode(
        rgb=rgb,
        pcd=pcd_from_depth(depth, intr_all, extr) if include_pcd else None,
        proprio=proprio[frames].copy(),
        action=np.ascontiguousarray(action, dtype=np.float32),
        instruction=f"move the gripper to the {colour} box",
        task=task,
        cameras=list(cameras),
        seed=int(seed),
        keyframes=keyframes,
        intrinsics=intr_all,
        extrinsics=extr,
        depth=depth.astype(np.float32) if include_depth else None,
        env_action=env_action,
        meta={
            "generator": "patchalign.data.synthetic",
            "mode": mode,
            "boxes": [b.to_json() for b in boxes],
            "target_colour": colour,
            "target_box": 0,
            "target_position": [float(v) for v in target],
        },
    ).validate()


def _render_frames(
    tcp: np.ndarray, boxes: Sequence[Box], cameras: Sequence[str], intrinsics: np.ndarray, size: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """rgb (F, ncam, 3, S, S) uint8, depth (F, ncam, S, S) float64, extrinsics (F, ncam, 4, 4)."""
    num = tcp.shape[0]
    rgb = np.empty((num, len(cameras), 3, size, size), dtype=np.uint8)
    depth = np.empty((num, len(cameras), size, size))
    extr = np.empty((num, len(cameras), 4, 4))
    for c, name in enumerate(cameras):
        eye, look = CAMERA_PRESETS[name]
        cam = look_at_extrinsics(eye, look)
        rays = camera_rays(intrinsics, cam, size)
        # The scene is static: render it once per camera, then only the gripper.
        static_depth, static_colour = _render_static(cam[:3, 3], rays, boxes)
        for f in range(num):
            d, col = _composite_gripper(cam[:3, 3], rays, static_depth, static_colour, tcp[f].astype(np.float64))
            depth[f, c] = d
            rgb[f, c] = np.clip(np.rint(col), 0, 255).astype(np.uint8).transpose(2, 0, 1)
            extr[f, c] = cam
    return rgb, depth, extr


def _env_actions(proprio: np.ndarray, action: np.ndarray) -> np.ndarray:
    """A Meta-World-like native action: (F, 4) = xyz step in cm, gripper +1 close / -1 open."""
    out = np.empty((proprio.shape[0], 4), dtype=np.float32)
    out[:, :3] = (action[:, :3] - proprio[:, :3]) * 100.0
    out[:, 3] = np.where(action[:, 7] < 0.5, 1.0, -1.0)
    return out


def make_synthetic_store(
    path: str | os.PathLike,
    *,
    episodes: int = 8,
    image_size: int = 64,
    seed: int = 0,
    tasks: Sequence[str] = DEFAULT_TASKS,
    num_frames: int = 10,
    num_boxes: int = 3,
    mode: SyntheticMode = "dense",
    cameras: Sequence[str] = ("front",),
    include_pcd: bool = True,
    include_depth: bool = False,
    exist_ok: bool = False,
) -> EpisodeStore:
    """Write a store of synthetic episodes; tasks cycle over ``tasks``.

    Episode i uses seed ``seed * 1_000_000 + i`` (recorded in the episode),
    so ``make_synthetic_episode(np.random.default_rng(ep.seed), task=ep.task,
    ...)`` reproduces it.

    Returns:
        The opened store.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if not tasks:
        raise ValueError("tasks is empty")
    for task in tasks:
        target_colour(task)
    store = EpisodeStore.create(
        path,
        exist_ok=exist_ok,
        metadata={
            "generator": "patchalign.data.synthetic",
            "seed": seed,
            "image_size": image_size,
            "tasks": list(tasks),
            "mode": mode,
            "cameras": list(cameras),
        },
    )
    for i in range(episodes):
        ep_seed = seed * 1_000_000 + i
        task = tasks[i % len(tasks)]
        if store.has_episode_with(task, ep_seed):
            continue  # resuming an interrupted generation
        ep = make_synthetic_episode(
            np.random.default_rng(ep_seed),
            task=task,
            image_size=image_size,
            num_frames=num_frames,
            num_boxes=num_boxes,
            mode=mode,
            cameras=cameras,
            include_pcd=include_pcd,
            include_depth=include_depth,
            seed=ep_seed,
        )
        store.write_episode(ep)
    return store
