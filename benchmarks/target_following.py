"""Does the scene tell the policy where the target is, and does the policy go there?

Two measurements on Meta-World tasks whose target moves between episodes (reach's goal ball,
button-press-topdown's button):

``patches``: render evaluation layouts, find the target's pixels (reach: the pixels whose depth
changes when the goal site is hidden; other tasks: none, only the nearest patch is reported) and
report, per ``patch_xyz`` mode, how far from the target the 3D position of its patch and of the
nearest patch lies, and what computing the positions of one frame costs (one call per frame and
mode; medians over the frames, so the first call's warm-up does not count).

``rollouts``: run a checkpoint closed loop (the evaluation's rollout and controller) and fit, per
axis, the slope of the hand's final position on the target's position over the episodes: 1 is a
policy that follows the target, 0 one that goes to the same place whatever the layout; and the
same slope for the end of the first plan, made before the hand has moved (what the scene alone
tells the policy, without its own motion to extrapolate). The same on the training layouts
(``--layouts collect``) separates "does not generalise" from "never learned to look".

    MUJOCO_GL=egl OMP_NUM_THREADS=1 python benchmarks/target_following.py patches --task reach-v3 --episodes 8
    MUJOCO_GL=egl OMP_NUM_THREADS=1 python benchmarks/target_following.py rollouts --checkpoint runs/mw3_patchalign_s0 \\
        --task reach-v3 --episodes 12 --layouts eval --out benchmarks/results/target_following_reach.json
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np

import patchalign.policy  # noqa: F401  (the policy stack before any EGL context: README, Meta-World)
from patchalign.atomic import write_json_atomic
from patchalign.envs.metaworld.env import MetaWorldEnv
from patchalign.envs.metaworld.seeds import episode_seed


def target_position(env: MetaWorldEnv) -> np.ndarray:
    """World xyz of the task's moving target: reach's goal, otherwise the first object."""
    raw = env.raw
    value = raw._target_pos if env.task == "reach-v3" else raw._get_pos_objects()[:3]
    return np.asarray(value, dtype=np.float64).copy()


def target_pixels(env: MetaWorldEnv, obs: dict[str, np.ndarray]) -> np.ndarray | None:
    """``(H, W)`` bool: pixels of reach's goal site (depth changes when it is hidden); else None."""
    if env.task != "reach-v3":
        return None
    import mujoco

    model = env.raw.model
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "goal")
    rgba = model.site_rgba[site].copy()
    model.site_rgba[site, 3] = 0.0
    try:
        hidden = env.observe()
    finally:
        model.site_rgba[site] = rgba
    return np.abs(obs["depth"][0] - hidden["depth"][0]) > 1e-4


def patches(args: argparse.Namespace) -> dict[str, Any]:
    import torch

    from patchalign.fusion import patch_positions

    modes = args.modes.split(",")
    env = MetaWorldEnv(args.task, cameras=[args.camera], image_size=args.image_size)
    rows = []
    try:
        for index in range(args.episodes):
            obs = env.reset(episode_seed("eval", args.seed, index))
            target = target_position(env)
            pixels = target_pixels(env, obs)
            pcd = torch.from_numpy(obs["pcd"])[None]
            valid = torch.isfinite(pcd).all(2)
            row: dict[str, Any] = {"episode": index, "target": target.round(4).tolist()}
            side = args.image_size // args.stride
            counts = None
            if pixels is not None:
                row["target_pixels"] = int(pixels.sum())
                counts = pixels.reshape(side, args.stride, side, args.stride).sum((1, 3)).reshape(-1)
            for mode in modes:
                started = time.perf_counter()
                xyz, patch_valid = patch_positions(pcd, valid, args.stride, mode)
                seconds = time.perf_counter() - started
                xyz, patch_valid = xyz[0].numpy(), patch_valid[0].numpy()
                dist = np.linalg.norm(xyz - target, axis=1)
                entry = {"nearest_patch_cm": round(100 * float(dist[patch_valid].min()), 2),
                         "ms_per_frame": round(1000 * seconds, 2)}
                if counts is not None:
                    # The patch holding most of the target's pixels.
                    entry["target_patch_cm"] = round(100 * float(dist[int(counts.argmax())]), 2)
                row[mode] = entry
            rows.append(row)
            print(json.dumps(row), flush=True)
    finally:
        env.close()
    summary = {mode: {key: float(np.median([r[mode][key] for r in rows])) for key in rows[0][mode]} for mode in modes}
    from patchalign.speed.timing import cpu_info, load_average

    return {"what": "patches", "task": args.task, "camera": args.camera, "image_size": args.image_size,
            "episodes": rows, "median": summary, "cpu": cpu_info(), "load": load_average(),
            "threads": torch.get_num_threads()}


def rollouts(args: argparse.Namespace) -> dict[str, Any]:
    from patchalign.envs.metaworld.evaluate import rollout_settings
    from patchalign.envs.metaworld.rollout import run_episode
    from patchalign.envs.predictors import CheckpointPredictor, preloaded
    from patchalign.train.checkpoint import resolve_checkpoint, train_config_of

    checkpoint = resolve_checkpoint(args.checkpoint)
    # The evaluation's own views, horizon, replanning and controller (patchalign eval).
    settings = rollout_settings(train_config_of(checkpoint))
    predictor = preloaded(CheckpointPredictor(str(checkpoint), precision=args.precision, seed=args.seed))
    env = settings.env_config.make(args.task, max_steps=args.max_steps)
    step = env.step
    track: list[np.ndarray] = []

    def tracked_step(action: np.ndarray, *, render: bool = True):
        out = step(action, render=render)
        track.append(env.tcp_position.copy())
        return out

    env.step = tracked_step  # type: ignore[method-assign]
    plans: list[np.ndarray] = []

    def recording(batch):
        out = predictor(batch)
        plans.append(out[0, :, :3].detach().cpu().numpy())
        return out

    rows = []
    try:
        for index in range(args.episodes):
            seed = episode_seed(args.layouts, args.seed, index)
            track.clear()
            plans.clear()
            result = run_episode(args.task, recording, seed=seed, nhist=settings.nhist, horizon=settings.horizon,
                                 replan_every=settings.replan_every, max_steps=args.max_steps, env=env,
                                 controller=settings.controller)
            env.reset(seed)  # the layout's target, before the episode moved anything
            target = target_position(env)
            path = np.stack(track)
            rows.append({"seed": seed, "success": bool(result["success"]), "target": target.round(4).tolist(),
                         "final": path[-1].round(4).tolist(), "first_plan_end": plans[0][-1].round(4).tolist(),
                         "closest_cm": round(100 * float(np.linalg.norm(path - target, axis=1).min()), 2)})
            print(json.dumps(rows[-1]), flush=True)
    finally:
        env.close()
    final = np.array([r["final"] for r in rows])
    first = np.array([r["first_plan_end"] for r in rows])
    target = np.array([r["target"] for r in rows])

    def slopes(of: np.ndarray) -> list[float | None]:
        return [round(float(np.polyfit(target[:, k], of[:, k], 1)[0]), 3) if target[:, k].std() > 1e-6 else None
                for k in range(3)]

    return {"what": "rollouts", "task": args.task, "checkpoint": str(checkpoint), "layouts": args.layouts,
            "episodes": rows, "successes": sum(r["success"] for r in rows),
            "slope_final_on_target": slopes(final),
            # The first plan is made before the hand has moved: whatever it knows of the target
            # there comes from the scene alone, not from extrapolating its own motion.
            "slope_first_plan_on_target": slopes(first),
            "final_std_cm": (100 * final.std(0)).round(2).tolist(), "target_std_cm": (100 * target.std(0)).round(2).tolist(),
            "median_closest_cm": float(np.median([r["closest_cm"] for r in rows]))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="what", required=True)
    p = sub.add_parser("patches", help="where the target's patch is, per patch_xyz mode")
    p.add_argument("--modes", default="masked_mean,front")
    p.add_argument("--camera", default="corner2_dp3")
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--stride", type=int, default=8)
    r = sub.add_parser("rollouts", help="slope of the final hand position on the target's, closed loop")
    r.add_argument("--checkpoint", required=True)
    r.add_argument("--layouts", choices=("eval", "collect"), default="eval")
    r.add_argument("--max-steps", type=int, default=200)
    r.add_argument("--precision", default="bf16")
    for q in (p, r):
        q.add_argument("--task", default="reach-v3")
        q.add_argument("--episodes", type=int, default=12)
        q.add_argument("--seed", type=int, default=0, help="base seed of the layouts (and the sampler)")
        q.add_argument("--out", default=None)
    args = parser.parse_args()
    report = patches(args) if args.what == "patches" else rollouts(args)
    summary = {k: v for k, v in report.items() if k != "episodes"}
    print(json.dumps(summary))
    if args.out:
        write_json_atomic(args.out, report)


if __name__ == "__main__":
    main()
