"""Meta-World tasks and environment: names, seeding, cameras, clouds, proprio.

The camera checks compare against MuJoCo itself (ray casts through the
scene), so a wrong axis flip, principal point or depth conversion fails
here, not only a self-consistent round trip.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from patchalign.envs.metaworld.tasks import (
    INSTRUCTIONS,
    MEDIUM_TASKS,
    TASK_NAMES,
    expert_class_name,
    instruction_for,
    parse_task_list,
    validate_task,
)


# ---------------------------------------------------------------- no simulator needed
def test_task_tables_cover_all_50_tasks():
    assert len(TASK_NAMES) == 50 and len(set(TASK_NAMES)) == 50
    assert set(INSTRUCTIONS) == set(TASK_NAMES)
    for task, sentence in INSTRUCTIONS.items():
        assert sentence and sentence == sentence.strip() and len(sentence.split()) >= 2, task
    # Every sentence is its own: two tasks with one instruction would be indistinguishable.
    assert len(set(INSTRUCTIONS.values())) == 50
    assert len(MEDIUM_TASKS) == 11 and set(MEDIUM_TASKS) <= set(TASK_NAMES)


def test_each_task_gives_its_own_support_height():
    from patchalign.envs.metaworld.tasks import RAISED_TABLE_TOP_Z, TABLE_CLEARANCE, region_floor

    assert region_floor("push-wall-v3") == pytest.approx(TABLE_CLEARANCE)
    assert region_floor("sweep-into-v3") == pytest.approx(0.05 + TABLE_CLEARANCE)
    assert all(region_floor(task) > TABLE_CLEARANCE for task in RAISED_TABLE_TOP_Z)
    with pytest.raises(ValueError, match="valid v3 tasks"):
        region_floor("sweep-into-v2")


def test_unknown_task_lists_valid_names():
    with pytest.raises(ValueError, match="pick-place-v3") as err:
        validate_task("pick-place-v2")
    assert "reach-v3" in str(err.value) and "'pick-place-v2'" in str(err.value)
    with pytest.raises(ValueError, match="valid v3 tasks"):
        instruction_for("nope")


def test_parse_task_list_sets_and_order():
    assert parse_task_list("reach-v3, pick-place-v3,reach-v3") == ["reach-v3", "pick-place-v3"]
    assert parse_task_list("medium") == list(MEDIUM_TASKS)
    assert parse_task_list("all") == list(TASK_NAMES)
    with pytest.raises(ValueError):
        parse_task_list(" , ")


def test_expert_class_names_follow_the_pattern_with_the_one_exception():
    assert expert_class_name("pick-place-v3") == "SawyerPickPlaceV3Policy"
    assert expert_class_name("button-press-topdown-wall-v3") == "SawyerButtonPressTopdownWallV3Policy"
    assert expert_class_name("peg-insert-side-v3") == "SawyerPegInsertionSideV3Policy"


@pytest.mark.slow  # a fresh interpreter importing torch: ~5 s on a busy machine
def test_package_imports_without_touching_metaworld():
    # The CLI module is imported by `patchalign --help`; it must not pull in the simulator.
    code = (
        "import argparse, sys, patchalign.apps.collect as cli, patchalign.envs.metaworld.tasks; "
        "cli.register(argparse.ArgumentParser().add_subparsers()); "
        "print('metaworld' in sys.modules, 'mujoco' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


def test_missing_metaworld_names_the_extra(monkeypatch):
    from patchalign.envs.metaworld._deps import import_metaworld

    monkeypatch.setitem(sys.modules, "metaworld", None)  # makes `import metaworld` fail
    with pytest.raises(ImportError, match=r"pip install 'patchalign\[metaworld\]'"):
        import_metaworld()


def test_ensure_gl_backend_picks_egl_headless(monkeypatch):
    from patchalign.envs import rendering

    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.delitem(sys.modules, "mujoco.gl_context", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    assert rendering.ensure_gl_backend() == "egl"
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert rendering.ensure_gl_backend() == "osmesa"  # an explicit choice is kept


def test_rotate_camera_180_moves_pixels_to_the_opposite_corner():
    from patchalign.envs.rendering import rotate_camera_180
    from patchalign.geometry import project_to_pixels

    h, w = 48, 64
    intrinsics = np.array([[50.0, 0, 30.2], [0, 52.0, 25.7], [0, 0, 1]])
    angle = 0.3
    pose = np.eye(4)
    pose[:3, :3] = [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]]
    pose[:3, 3] = [0.1, -0.2, 0.05]
    new_k, new_pose = rotate_camera_180(intrinsics, pose, h, w)
    points = torch.tensor(np.random.default_rng(0).uniform([-0.3, -0.3, 0.8], [0.3, 0.3, 1.5], (20, 3)))
    points = torch.from_numpy(pose[:3, :3]) @ points.T + torch.from_numpy(pose[:3, 3:])
    uv, _ = project_to_pixels(points.T, torch.from_numpy(intrinsics), torch.from_numpy(pose))
    uv_rot, _ = project_to_pixels(points.T, torch.from_numpy(new_k), torch.from_numpy(new_pose))
    expected = torch.stack([(w - 1) - uv[:, 0], (h - 1) - uv[:, 1]], dim=-1)
    torch.testing.assert_close(uv_rot, expected)


# ---------------------------------------------------------------- with the simulator
@pytest.fixture(scope="module")
def mw():
    return pytest.importorskip("metaworld")


@pytest.fixture(scope="module")
def env(mw):
    from patchalign.envs.metaworld.env import MetaWorldEnv

    with MetaWorldEnv("pick-place-v3", seed=0, cameras=("corner2", "topview"), image_size=96) as e:
        yield e


def _layout(env, seed):
    env.reset(seed=seed)
    state = env.state_observation
    return np.concatenate([state[4:7], state[-3:]])  # object and goal positions


@pytest.mark.metaworld
def test_installed_tasks_and_experts_match_the_static_tables(mw):
    from metaworld.policies import ENV_POLICY_MAP

    from patchalign.envs.metaworld.tasks import available_tasks, expert_policy

    assert available_tasks() == sorted(TASK_NAMES)
    for task in TASK_NAMES:
        assert expert_class_name(task) == ENV_POLICY_MAP[task].__name__
    assert type(expert_policy("peg-insert-side-v3")).__name__ == "SawyerPegInsertionSideV3Policy"


@pytest.mark.metaworld
def test_seeds_give_reproducible_and_distinct_layouts(env):
    first = _layout(env, 11)
    other = _layout(env, 12)
    again = _layout(env, 11)
    np.testing.assert_array_equal(first, again)
    assert np.linalg.norm(first[:3] - other[:3]) > 1e-3  # the puck moved
    assert np.linalg.norm(first[3:] - other[3:]) > 1e-3  # the goal moved
    # Seeding must not depend on numpy's global generator (Meta-World's fallback).
    np.random.seed(123)
    a = _layout(env, 5)
    np.random.seed(999)
    b = _layout(env, 5)
    np.testing.assert_array_equal(a, b)


@pytest.mark.metaworld
def test_reset_without_seed_continues_a_reproducible_stream(mw):
    from patchalign.envs.metaworld.env import MetaWorldEnv

    layouts = []
    for _ in range(2):
        with MetaWorldEnv("reach-v3", seed=7, render=False) as e:
            e.reset()
            first = e.state_observation[-3:]
            e.reset()
            layouts.append((first, e.state_observation[-3:]))
    np.testing.assert_array_equal(layouts[0][0], layouts[1][0])
    np.testing.assert_array_equal(layouts[0][1], layouts[1][1])
    assert not np.allclose(layouts[0][0], layouts[0][1])  # a new layout per episode
    with MetaWorldEnv("reach-v3", seed=7, render=False) as e:  # reset() first == reset(seed=7)
        e.reset(seed=7)
        np.testing.assert_array_equal(e.state_observation[-3:], layouts[0][0])


@pytest.mark.metaworld
def test_observation_layout(env):
    obs = env.reset(seed=3)
    assert obs["rgb"].shape == (2, 3, 96, 96) and obs["rgb"].dtype == np.uint8
    assert obs["depth"].shape == (2, 96, 96) and obs["depth"].dtype == np.float32
    assert obs["pcd"].shape == (2, 3, 96, 96) and obs["pcd"].dtype == np.float32
    assert obs["intrinsics"].shape == (2, 3, 3) and obs["extrinsics"].shape == (2, 4, 4)
    proprio = obs["proprio"]
    assert proprio.shape == (8,) and proprio.dtype == np.float32
    np.testing.assert_allclose(proprio[:3], env.tcp_position, atol=1e-6)
    # The TCP is between the fingers, ~4.5 cm below the hand body (state[0:3]).
    assert 0.035 < env.state_observation[2] - proprio[2] < 0.055
    # The hand points down: Meta-World holds the mocap at wxyz (1, 0, 1, 0)/sqrt(2),
    # i.e. xyzw (0, 0.707, 0, 0.707); the hand follows it within a few degrees.
    assert abs(np.linalg.norm(proprio[3:7]) - 1) < 1e-5 and proprio[6] >= 0
    assert np.dot(proprio[3:7], [0, np.sqrt(0.5), 0, np.sqrt(0.5)]) > 0.99
    assert proprio[7] == pytest.approx(1.0, abs=0.02)  # reset opens the gripper
    finite = np.isfinite(obs["pcd"][:, 0])
    assert finite.mean() > 0.1
    assert env.workspace.contains(obs["pcd"].transpose(0, 2, 3, 1)[finite]).all()


@pytest.mark.metaworld
def test_cloud_matches_mujoco_ray_casts(env):
    import mujoco

    obs = env.reset(seed=4)
    model, data = env.raw.model, env.raw.data
    near = model.vis.map.znear * model.stat.extent
    visible_groups = np.array([1, 1, 1, 0, 0, 0], dtype=np.uint8)  # what the renderer draws
    rng = np.random.default_rng(0)
    for cam in range(2):
        k, pose = obs["intrinsics"][cam].astype(np.float64), obs["extrinsics"][cam].astype(np.float64)
        errors = []
        for u, v in rng.integers(0, 96, size=(150, 2)):
            depth = obs["depth"][cam, v, u]
            if depth <= 0:
                continue
            ray = pose[:3, :3] @ np.array([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], 1.0])
            geom = np.zeros(1, dtype=np.int32)
            dist = mujoco.mj_ray(model, data, pose[:3, 3], ray / np.linalg.norm(ray), visible_groups, 1, -1, geom)
            if dist > near:
                # mj_ray measures along the unit ray; depth is its z in the camera frame.
                errors.append(abs(dist / np.linalg.norm(ray) - depth))
        errors = np.array(errors)
        assert len(errors) > 50
        # Edge pixels may hit a neighbouring surface; the bulk must agree to well under a millimetre.
        assert np.median(errors) < 1e-4 and np.mean(errors < 2e-3) > 0.95, env.camera_names[cam]


@pytest.mark.metaworld
def test_cloud_reprojects_onto_its_pixels(env):
    from patchalign.geometry import project_to_pixels

    obs = env.reset(seed=5)
    for cam in range(2):
        xyz = torch.from_numpy(obs["pcd"][cam]).reshape(3, -1).T.double()
        valid = torch.isfinite(xyz).all(-1)
        uv, z = project_to_pixels(
            xyz[valid], torch.from_numpy(obs["intrinsics"][cam]).double(), torch.from_numpy(obs["extrinsics"][cam]).double()
        )
        rows, cols = np.divmod(np.flatnonzero(valid.numpy()), 96)
        np.testing.assert_allclose(uv[:, 0].numpy(), cols, atol=1e-3)
        np.testing.assert_allclose(uv[:, 1].numpy(), rows, atol=1e-3)
        np.testing.assert_allclose(z.numpy(), obs["depth"][cam].reshape(-1)[valid.numpy()], rtol=1e-4)


@pytest.mark.metaworld
def test_upside_down_cameras_are_turned_upright_consistently(mw):
    from patchalign.envs.metaworld.env import MetaWorldEnv
    from patchalign.geometry import project_to_pixels

    kwargs = dict(seed=2, cameras=("corner2",), image_size=64)
    with MetaWorldEnv("reach-v3", upright=False, **kwargs) as raw_env, MetaWorldEnv("reach-v3", **kwargs) as up_env:
        raw, up = raw_env.reset(seed=2), up_env.reset(seed=2)
    np.testing.assert_array_equal(up["rgb"][0], raw["rgb"][0][:, ::-1, ::-1])
    np.testing.assert_array_equal(up["depth"][0], raw["depth"][0][::-1, ::-1])
    # In the upright image the world's up points up: a point above another has a smaller row.
    low = torch.tensor([[0.0, 0.6, 0.0], [0.0, 0.6, 0.3]], dtype=torch.float64)
    uv, _ = project_to_pixels(low, torch.from_numpy(up["intrinsics"][0]).double(), torch.from_numpy(up["extrinsics"][0]).double())
    assert uv[1, 1] < uv[0, 1]
    uv_raw, _ = project_to_pixels(low, torch.from_numpy(raw["intrinsics"][0]).double(), torch.from_numpy(raw["extrinsics"][0]).double())
    assert uv_raw[1, 1] > uv_raw[0, 1]  # the raw corner2 image is upside down
    # Both camera models describe the same clouds.
    np.testing.assert_allclose(up["pcd"][0], raw["pcd"][0][:, ::-1, ::-1], atol=1e-5, equal_nan=True)


@pytest.mark.metaworld
def test_closing_the_gripper_lowers_openness_and_step_contract(mw):
    from patchalign.envs.metaworld.env import MetaWorldEnv

    with MetaWorldEnv("reach-v3", seed=0, render=False, max_steps=25) as e:
        obs = e.reset(seed=0)
        assert set(obs) == {"proprio"}
        with pytest.raises(ValueError, match=r"\(4,\) action"):
            e.step(np.zeros(3))
        with pytest.raises(ValueError, match="non-finite"):
            e.step(np.array([0, 0, np.nan, 0]))
        for i in range(25):
            obs, reward, success, truncated = e.step(np.array([0.0, 0.0, 0.0, 1.0]))
            assert truncated == (i == 24) and isinstance(success, bool) and isinstance(reward, float)
        assert obs["proprio"][7] < 0.05  # closed on nothing
        with pytest.raises(RuntimeError, match="reset"):
            e.step(np.zeros(4))


@pytest.mark.metaworld
def test_bad_camera_and_fast_quality_settings(mw):
    from patchalign.envs.metaworld.env import MetaWorldEnv

    with pytest.raises(ValueError, match="corner2"):
        MetaWorldEnv("reach-v3", cameras=("nope",))
    with pytest.raises(ValueError, match="fast"):
        MetaWorldEnv("reach-v3", render_quality="best")
    with MetaWorldEnv("reach-v3", cameras=("corner2",), image_size=32) as e:
        quality = e.raw.model.vis.quality
        assert quality.offsamples == 0 and quality.shadowsize == 0
        e.reset(seed=0)


# ---------------------------------------------------------------- camera placements and crops
def test_camera_placement_validation():
    from patchalign.envs.rendering import CameraPlacement

    with pytest.raises(ValueError, match="position"):
        CameraPlacement(base="corner2", position=(0.0, 1.0))
    with pytest.raises(ValueError, match="position"):
        CameraPlacement(base="corner2", position=(0.0, np.nan, 1.0))
    with pytest.raises(ValueError, match="differ"):
        CameraPlacement(base="corner2", position=(0.0, 0.5, 1.0), look_at=(0.0, 0.5, 1.0))
    with pytest.raises(ValueError, match="straight"):
        CameraPlacement(base="corner2", position=(0.0, 0.5, 1.0), look_at=(0.0, 0.5, 0.0))
    with pytest.raises(ValueError, match="fovy"):
        CameraPlacement(base="corner2", position=(0.0, 0.5, 1.0), fovy=180.0)
    placed = CameraPlacement(base="corner2", position=[1, 2, 3], look_at=np.array([0, 0, 0]), fovy=50)
    assert placed.position == (1.0, 2.0, 3.0) and placed.look_at == (0.0, 0.0, 0.0) and placed.fovy == 50.0


def test_workspaces_keep_the_old_box_and_drop_the_table_plane():
    from patchalign.envs.metaworld.tasks import (
        ABOVE_TABLE_WORKSPACE,
        DEFAULT_WORKSPACE,
        TABLE_TOP_Z,
        TABLE_WORKSPACE,
        WORKSPACES,
        workspace_named,
    )

    # Stores collected so far record this box; it must not move.
    assert TABLE_WORKSPACE.to_dict() == {"lower": [-0.6, 0.25, -0.05], "upper": [0.6, 1.05, 0.6]}
    assert DEFAULT_WORKSPACE == TABLE_WORKSPACE
    assert ABOVE_TABLE_WORKSPACE.upper == TABLE_WORKSPACE.upper
    assert ABOVE_TABLE_WORKSPACE.lower[:2] == TABLE_WORKSPACE.lower[:2]
    assert TABLE_TOP_Z < ABOVE_TABLE_WORKSPACE.lower[2] < TABLE_TOP_Z + 0.01
    assert workspace_named("above_table", "reach-v3") == ABOVE_TABLE_WORKSPACE
    assert workspace_named("table", "sweep-into-v3") is TABLE_WORKSPACE and set(WORKSPACES) == {"table", "above_table"}
    raised = workspace_named("above_table", "sweep-into-v3")  # a raised table with a hole
    assert raised.lower[2] == pytest.approx(0.055) and raised.upper == ABOVE_TABLE_WORKSPACE.upper
    with pytest.raises(ValueError, match="above_table"):
        workspace_named("floor", "reach-v3")
    with pytest.raises(ValueError, match="valid v3 tasks"):
        workspace_named("table", "nope")


@pytest.mark.metaworld
@pytest.mark.parametrize("task", ["reach-v3", "pick-out-of-hole-v3"])
def test_table_top_sits_at_the_table_top_height(mw, task):
    """The table plane of the cloud lies at the task's table top, and the above-table crop removes it."""
    from patchalign.envs.metaworld.env import MetaWorldEnv
    from patchalign.envs.metaworld.tasks import TABLE_WORKSPACE, above_table_workspace, table_top_z

    with MetaWorldEnv(task, cameras=("corner2_dp3",), image_size=64, workspace=TABLE_WORKSPACE) as e:
        xyz = e.reset(seed=0)["pcd"][0].reshape(3, -1).T
    xyz = xyz[np.isfinite(xyz[:, 0])]
    top = table_top_z(task)
    near_plane = np.abs(xyz[:, 2] - top) < 0.003
    assert near_plane.mean() > 0.5  # most of this view is table
    # All but a few edge pixels (where an object's rim meets the table) lie on the plane.
    assert np.quantile(np.abs(xyz[near_plane, 2] - top), 0.99) < 5e-4
    kept = above_table_workspace(task).contains(xyz)
    assert not kept[near_plane].any() and kept.sum() > 0


@pytest.mark.metaworld
def test_dp3_placement_is_the_moved_corner2_in_rendering_and_camera_model(mw):
    """corner2_dp3 is corner2 moved to 3D Diffusion Policy's position. metaworld ships the same
    pose and field of view as corner4, so images, pinhole model and cloud must equal corner4's
    and differ from corner2's: a placement applied after the kinematics, or one that moved
    the render but not the extrinsics, fails here."""
    from patchalign.envs.metaworld.env import MetaWorldEnv

    kwargs = dict(seed=1, image_size=64)
    obs = {}
    for cam in ("corner2", "corner2_dp3", "corner4"):
        with MetaWorldEnv("pick-place-v3", cameras=(cam,), **kwargs) as e:
            obs[cam] = e.reset(seed=1)
            if cam == "corner2_dp3":
                np.testing.assert_allclose(e.raw.model.cam_pos[e.raw.model.camera("corner2").id], (0.75, 0.075, 0.7))
                assert e.camera_names == ["corner2_dp3"]
    placed, twin, stock = obs["corner2_dp3"], obs["corner4"], obs["corner2"]
    for key in ("rgb", "depth", "intrinsics", "extrinsics"):
        np.testing.assert_array_equal(placed[key], twin[key], err_msg=key)
    np.testing.assert_array_equal(placed["pcd"], twin["pcd"])
    np.testing.assert_allclose(placed["extrinsics"][0][:3, 3], (0.75, 0.075, 0.7), atol=1e-6)
    assert np.abs(placed["extrinsics"][0][:3, 3] - stock["extrinsics"][0][:3, 3]).max() > 0.3
    assert np.isfinite(placed["pcd"][0, 0]).mean() > 2 * np.isfinite(stock["pcd"][0, 0]).mean()


@pytest.mark.metaworld
def test_look_at_placement_sees_its_target_and_the_gripper(mw, monkeypatch):
    """A look-at placement with its own field of view: the target projects to the image centre,
    the cloud lands on what MuJoCo's ray casts hit, and the gripper's fingers appear among the
    points around the tool-centre point."""
    import mujoco

    from patchalign.envs.metaworld import env as env_module
    from patchalign.envs.metaworld.env import MetaWorldEnv
    from patchalign.envs.metaworld.tasks import TABLE_WORKSPACE
    from patchalign.envs.rendering import CameraPlacement
    from patchalign.geometry import project_to_pixels

    size, target = 64, (0.0, 0.6, 0.15)
    placement = CameraPlacement(base="corner3", position=(0.55, 0.2, 0.5), look_at=target, fovy=50.0)
    monkeypatch.setitem(env_module.CAMERA_PLACEMENTS, "test_look_at", placement)
    with MetaWorldEnv("reach-v3", seed=0, cameras=("test_look_at", "corner2"), image_size=size, workspace=None) as e:
        obs = e.reset(seed=0)
        model, data, tcp = e.raw.model, e.raw.data, e.tcp_position
        assert model.cam_fovy[model.camera("corner3").id] == 50.0
        k, pose = obs["intrinsics"][0].astype(np.float64), obs["extrinsics"][0].astype(np.float64)
        uv, z = project_to_pixels(torch.tensor([target], dtype=torch.float64), torch.from_numpy(k), torch.from_numpy(pose))
        np.testing.assert_allclose(uv[0].numpy(), [(size - 1) / 2] * 2, atol=1e-6)
        assert pose[2, 1] < 0  # upright: the image's down axis points down in the world
        # Depth and pose agree with MuJoCo's own ray casts from the placed camera.
        errors = []
        for u, v in np.random.default_rng(0).integers(0, size, size=(100, 2)):
            ray = pose[:3, :3] @ np.array([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], 1.0])
            geom = np.zeros(1, dtype=np.int32)
            dist = mujoco.mj_ray(model, data, pose[:3, 3], ray / np.linalg.norm(ray), np.array([1, 1, 1, 0, 0, 0], np.uint8), 1, -1, geom)
            if dist > 0:
                errors.append(abs(dist / np.linalg.norm(ray) - obs["depth"][0, v, u]))
        assert len(errors) > 50 and np.median(errors) < 1e-4
        # The fingers (about 5 cm either side of the TCP when open) are among the points.
        xyz = obs["pcd"][0].reshape(3, -1).T
        near_tcp = np.linalg.norm(xyz - tcp, axis=1) < 0.06
        assert near_tcp.sum() >= 5
        # Seen from the stock corner2, the placed camera's points lie on the surfaces corner2
        # sees: corner2's point at the pixel a point projects to is that point (up to the
        # pixel's footprint) unless something occludes it; a wrong pose is off by decimetres.
        seen = xyz[TABLE_WORKSPACE.contains(xyz)]  # the static scene, not the floor far behind it
        k2, pose2 = (torch.from_numpy(obs[key][1].astype(np.float64)) for key in ("intrinsics", "extrinsics"))
        uv2, z2 = project_to_pixels(torch.from_numpy(seen).double(), k2, pose2)
        cols, rows = uv2.round().long().unbind(-1)
        inside = ((cols >= 0) & (cols < size) & (rows >= 0) & (rows < size) & (z2 > 0)).numpy()
        other = obs["pcd"][1].transpose(1, 2, 0)[rows.numpy()[inside], cols.numpy()[inside]]
        gap = np.linalg.norm(other - seen[inside], axis=1)
        # corner2 is far: at 64x64 one of its pixels spans 2-3 cm of table.
        assert inside.sum() > 500 and np.nanmedian(gap) < 0.025 and np.nanmean(gap < 0.04) > 0.85


@pytest.mark.metaworld
def test_two_names_for_one_model_camera_are_refused(mw):
    from patchalign.envs.metaworld.env import MetaWorldEnv

    with pytest.raises(ValueError, match="same model camera"):
        MetaWorldEnv("reach-v3", cameras=("corner2", "corner2_dp3"), image_size=32)
    with pytest.raises(ValueError, match="corner2_dp3"):
        MetaWorldEnv("reach-v3", cameras=("nope",), image_size=32)
