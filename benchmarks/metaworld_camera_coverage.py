"""How much of a Meta-World camera's image carries a 3D point, per camera and crop.

The policy lifts one 3D token per image patch (8x8 pixels at 128x128:
16x16 = 256 patches), and a patch without a single valid point gives its
token no geometry. This script renders the scripted expert's episodes from
each camera and reports, for each workspace crop and phase of the episode
(reset, the middle step, the last step):

- ``valid_px``: fraction of pixels with a point inside the crop;
- ``patches``: number of 8x8 patches with at least one such point;
- ``table``: share of the points of ``TABLE_WORKSPACE`` that lie on the
  table plane (below the task's ``above_table_workspace`` lower z), the same
  for every crop (what the above-table crop removes);
- ``grip`` / ``obj``: whether a point of the crop lies within
  ``--near-gripper`` of the tool-centre point (the open fingers are 5 cm
  either side of it) / ``--near`` of the first object (visible, not
  occluded or cut off);
- ``px_obj`` / ``px_grip`` / ``px_arm``: fraction of the image's pixels
  that carry a point of the crop on the task's objects and fixtures / the
  gripper (hand, claws, pads) / the rest of the robot (a MuJoCo ray cast
  per pixel names the body it hits);
- ``goal_in``: whether the goal projects inside the image (goals are sites,
  often not drawn, so only the frame is checked).

Extra placements for a search: ``--placement name=base:x,y,z[:lx,ly,lz[:fovy]]``
(position, optional look-at point, optional vertical field of view).

Usage::

    MUJOCO_GL=egl OMP_NUM_THREADS=1 python benchmarks/metaworld_camera_coverage.py \\
        --cameras corner2,corner2_dp3 --out benchmarks/results/metaworld-camera-coverage/metaworld_camera_coverage.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

# The demo's tasks, the 5 medium tasks of the ablation (RESULTS.md) and two others.
DEFAULT_TASKS = (
    "reach-v3,button-press-topdown-v3,drawer-close-v3,"
    "coffee-pull-v3,coffee-push-v3,push-wall-v3,soccer-v3,sweep-into-v3,"
    "pick-place-v3,assembly-v3"
)
PATCH = 8
PHASES = ("reset", "mid", "end")
# Bodies of the scene that are not the task's objects, by what they are.
GRIPPER_BODIES = ("hand", "rightclaw", "rightpad", "leftclaw", "leftpad")
NOT_OBJECT_BODIES = ("world", "tablelink", "RetainingWall")


def parse_placement(spec: str) -> tuple[str, Any]:
    """``name=base:x,y,z[:lx,ly,lz[:fovy]]`` -> (name, CameraPlacement)."""
    from patchalign.envs.rendering import CameraPlacement

    name, _, rest = spec.partition("=")
    parts = rest.split(":")
    if not name or len(parts) < 2 or len(parts) > 4:
        raise ValueError(f"--placement must be name=base:x,y,z[:lx,ly,lz[:fovy]], got {spec!r}")
    triple = lambda text: tuple(float(v) for v in text.split(","))  # noqa: E731
    look_at = triple(parts[2]) if len(parts) > 2 and parts[2] else None
    fovy = float(parts[3]) if len(parts) > 3 else None
    return name, CameraPlacement(base=parts[0], position=triple(parts[1]), look_at=look_at, fovy=fovy)


def body_categories(model: Any) -> np.ndarray:
    """``(ngeom,)`` int per geom: 0 task object or fixture, 1 gripper, 2 rest of the robot, 3 table, wall, world."""
    categories = np.zeros(model.ngeom, dtype=np.int64)
    for geom in range(model.ngeom):
        body = model.body(int(model.geom_bodyid[geom]))
        root = model.body(int(model.body_rootid[body.id])).name
        if body.name in GRIPPER_BODIES:
            categories[geom] = 1
        elif root == "base":  # the Sawyer's tree: pedestal, arm links, head
            categories[geom] = 2
        elif body.name in NOT_OBJECT_BODIES:
            categories[geom] = 3
    return categories


def pixel_geoms(env: Any, intrinsics: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """``(H, W)`` int: the geom each pixel's ray hits first (-1: none), drawn groups only."""
    import mujoco

    height, width = env.height, env.width
    v, u = np.mgrid[0:height, 0:width]
    rays = np.stack([(u - intrinsics[0, 2]) / intrinsics[0, 0], (v - intrinsics[1, 2]) / intrinsics[1, 1],
                     np.ones((height, width))], axis=-1).reshape(-1, 3) @ pose[:3, :3].T
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    geoms = np.zeros(height * width, dtype=np.int32)
    dist = np.zeros(height * width)
    # Geom groups 0-2 are what the renderer draws (mjvOption's default).
    mujoco.mj_multiRay(env.raw.model, env.raw.data, pose[:3, 3].copy(), rays.reshape(-1),
                       np.array([1, 1, 1, 0, 0, 0], np.uint8), 1, -1, geoms, dist, height * width, 100.0)
    return geoms.reshape(height, width)


def frame_metrics(obs: dict[str, np.ndarray], env: Any, near: float, near_gripper: float,
                  categories: np.ndarray) -> dict[str, dict[str, float]]:
    """Coverage of one single-camera frame rendered with no crop, per named crop."""
    from patchalign.envs.metaworld.tasks import TABLE_WORKSPACE, WORKSPACES, workspace_named

    xyz = obs["pcd"][0].transpose(1, 2, 0)  # (H, W, 3), no crop: NaN only where nothing was hit
    height, width = xyz.shape[:2]
    in_table_box = TABLE_WORKSPACE.contains(xyz)
    on_plane = in_table_box & (xyz[..., 2] < workspace_named("above_table", env.task).lower[2])
    table_share = float(on_plane.sum() / max(1, in_table_box.sum()))
    state = env.state_observation
    tcp, obj, goal = env.tcp_position, state[4:7], state[-3:]
    k, pose = obs["intrinsics"][0].astype(np.float64), obs["extrinsics"][0].astype(np.float64)
    cam = np.linalg.inv(pose) @ np.append(goal, 1.0)
    u, v = k[0, 0] * cam[0] / cam[2] + k[0, 2], k[1, 1] * cam[1] / cam[2] + k[1, 2]
    goal_in = bool(cam[2] > 0 and -0.5 <= u <= width - 0.5 and -0.5 <= v <= height - 0.5)
    geoms = pixel_geoms(env, k, pose)
    category = np.where(geoms >= 0, categories[np.maximum(geoms, 0)], -1)
    out = {}
    for name in WORKSPACES:
        valid = workspace_named(name, env.task).contains(xyz)
        patches = valid.reshape(height // PATCH, PATCH, width // PATCH, PATCH).any(axis=(1, 3))
        points = xyz[valid]
        dist = lambda p: float(np.min(np.linalg.norm(points - p, axis=1))) if len(points) else np.inf  # noqa: E731
        out[name] = {
            "valid_px": float(valid.mean()),
            "patches": int(patches.sum()),
            "table": table_share,
            "grip": float(dist(tcp) < near_gripper),
            "obj": float(dist(obj) < near),
            "goal_in": float(goal_in),
            "px_obj": float((valid & (category == 0)).mean()),
            "px_grip": float((valid & (category == 1)).mean()),
            "px_arm": float((valid & (category == 2)).mean()),
        }
    return out


def expert_length(task: str, seed: int, max_steps: int) -> int:
    """Steps the scripted expert takes to succeed (or ``max_steps``)."""
    from patchalign.envs.metaworld.env import MetaWorldEnv
    from patchalign.envs.metaworld.tasks import expert_policy

    expert = expert_policy(task)
    with MetaWorldEnv(task, seed=seed, render=False, max_steps=max_steps) as env:
        env.reset(seed=seed)
        for step in range(1, max_steps + 1):
            _, _, success, _ = env.step(expert.get_action(env.state_observation), render=False)
            if success:
                return step
    return max_steps


def measure(task: str, camera: str, seed: int, length: int, image_size: int, near: float, near_gripper: float,
            save_png: Path | None) -> dict[str, dict[str, dict[str, float]]]:
    """Metrics at reset, the middle and the last step of one expert episode."""
    from patchalign.envs.metaworld.env import MetaWorldEnv
    from patchalign.envs.metaworld.tasks import expert_policy

    at = {0: "reset", length // 2: "mid", length: "end"}
    expert = expert_policy(task)
    result: dict[str, dict[str, dict[str, float]]] = {}
    with MetaWorldEnv(task, seed=seed, cameras=(camera,), image_size=image_size, workspace=None,
                      max_steps=max(length, 1)) as env:
        env.reset(seed=seed)
        categories = body_categories(env.raw.model)
        for step in range(length + 1):
            if step in at:
                obs = env.observe()
                result[at[step]] = frame_metrics(obs, env, near, near_gripper, categories)
                if save_png is not None:
                    from PIL import Image

                    save_png.mkdir(parents=True, exist_ok=True)
                    Image.fromarray(obs["rgb"][0].transpose(1, 2, 0)).save(save_png / f"{task}_{camera}_{at[step]}.png")
            if step < length:
                env.step(expert.get_action(env.state_observation), render=False)
    return result


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", default=DEFAULT_TASKS, help="comma-separated tasks or task sets")
    p.add_argument("--cameras", default="corner2,corner2_dp3", help="camera names or placements")
    p.add_argument("--placement", action="append", default=[], help="extra placement name=base:x,y,z[:lx,ly,lz[:fovy]]")
    p.add_argument("--seeds", default="0", help="comma-separated episode seeds")
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--max-steps", type=int, default=300, help="cap on the expert episode")
    p.add_argument("--near", type=float, default=0.04, help="metres: a point this close to the object sees it")
    p.add_argument("--near-gripper", type=float, default=0.06, help="metres: a point this close to the TCP sees the gripper")
    p.add_argument("--png", type=Path, default=None, help="save each measured frame here")
    p.add_argument("--out", type=Path, default=None, help="JSON output")
    args = p.parse_args(argv)
    if args.image_size % PATCH:
        p.error(f"--image-size must be a multiple of {PATCH}")
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    torch.set_num_threads(1)
    from patchalign.envs.metaworld.tasks import CAMERA_PLACEMENTS, WORKSPACES, parse_task_list, workspace_named
    from patchalign.speed.timing import cpu_info

    # Extra placements are registered for this process only.
    CAMERA_PLACEMENTS.update(dict(parse_placement(spec) for spec in args.placement))
    tasks = parse_task_list(args.tasks)
    cameras = [c.strip() for c in args.cameras.split(",") if c.strip()]
    seeds = [int(s) for s in args.seeds.split(",")]
    started = time.perf_counter()
    rows: list[dict[str, Any]] = []
    for task in tasks:
        for seed in seeds:
            length = expert_length(task, seed, args.max_steps)
            for camera in cameras:
                for phase, by_crop in measure(task, camera, seed, length, args.image_size, args.near,
                                                       args.near_gripper, args.png).items():
                    for crop, metrics in by_crop.items():
                        rows.append({"task": task, "seed": seed, "camera": camera, "crop": crop, "phase": phase,
                                     "steps": length, **metrics})
    total = (args.image_size // PATCH) ** 2
    print(f"patches: of {total} ({PATCH}x{PATCH} px at {args.image_size}^2); mean over seeds and phases {PHASES}")
    keys = ("valid_px", "patches", "table", "grip", "obj", "goal_in", "px_obj", "px_grip", "px_arm")
    header = (f"{'task':26s} {'camera':14s} {'crop':12s} {'valid_px':>8s} {'patches':>7s} {'min':>4s} {'table':>6s} "
              f"{'grip':>5s} {'obj':>5s} {'goal_in':>7s} {'px_obj':>7s} {'px_grip':>7s} {'px_arm':>7s}")
    print(header)
    summary = []
    for task in [*tasks, "MEAN"]:
        for camera in cameras:
            for crop in WORKSPACES:
                sel = [r for r in rows if r["camera"] == camera and r["crop"] == crop and task in ("MEAN", r["task"])]
                mean = {k: float(np.mean([r[k] for r in sel])) for k in keys}
                mean["min_patches"] = int(min(r["patches"] for r in sel))
                summary.append({"task": task, "camera": camera, "crop": crop, **mean})
                print(f"{task:26s} {camera:14s} {crop:12s} {mean['valid_px']:8.3f} {mean['patches']:7.1f} "
                      f"{mean['min_patches']:4d} {mean['table']:6.2f} {mean['grip']:5.2f} {mean['obj']:5.2f} "
                      f"{mean['goal_in']:7.2f} {mean['px_obj']:7.3f} {mean['px_grip']:7.3f} {mean['px_arm']:7.3f}")
    seconds = time.perf_counter() - started
    print(f"{len(rows) // len(WORKSPACES)} frames in {seconds:.0f} s on {cpu_info()['cpu']}")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        placements = {name: {"base": pl.base, "position": pl.position, "look_at": pl.look_at, "fovy": pl.fovy}
                      for name, pl in CAMERA_PLACEMENTS.items() if name in cameras}
        workspaces = {name: {task: workspace_named(name, task).to_dict() for task in tasks} for name in WORKSPACES}
        args.out.write_text(json.dumps({"cpu": cpu_info(), "argv": sys.argv[1:], "placements": placements,
                                        "workspaces": workspaces, "patches_total": total, "summary": summary,
                                        "frames": rows}, indent=1))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
