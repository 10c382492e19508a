"""CALVIN readers: camera model, Euler convention, language segments, conversion.

The synthetic data sets are written in CALVIN's exact layout (formats.md);
the camera tests render known points with a pybullet-style projection built
independently here.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
import torch

from patchalign.data import EpisodeStore
from patchalign.envs.conversion import UnsafePickleError
from patchalign.envs.calvin.format import (
    PAPER_TASK_IDS,
    STANDARD_STATIC_CAMERA,
    CalvinStaticCamera,
    convert_calvin,
    euler_xyz_to_quaternion,
    gripper_action_to_openness,
    load_static_camera,
    quaternion_to_euler_xyz,
    read_calvin_frame,
    read_language_segments,
    resolve_tasks,
)
from patchalign.geometry import quaternion_to_matrix


# ----------------------------------------------------------------- rotations
def axis_rotation(angle: np.ndarray, axis: int) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    m = np.zeros(angle.shape + (3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    m[..., axis, axis] = 1.0
    m[..., i, i], m[..., j, j], m[..., i, j], m[..., j, i] = c, c, -s, s
    return m


def test_euler_to_quaternion_is_pybullets_fixed_axis_convention():
    rng = np.random.default_rng(0)
    euler = np.stack([rng.uniform(-3, 3, 200), rng.uniform(-1.5, 1.5, 200), rng.uniform(-3, 3, 200)], axis=1)
    q = euler_xyz_to_quaternion(euler)
    expected = axis_rotation(euler[:, 2], 2) @ axis_rotation(euler[:, 1], 1) @ axis_rotation(euler[:, 0], 0)
    got = quaternion_to_matrix(torch.from_numpy(q), order="xyzw").numpy()
    np.testing.assert_allclose(got, expected, atol=1e-12)
    # Known value: roll of 90 degrees about x.
    np.testing.assert_allclose(euler_xyz_to_quaternion([math.pi / 2, 0, 0]), [math.sqrt(0.5), 0, 0, math.sqrt(0.5)], atol=1e-15)
    # Not the intrinsic-XYZ reading 3DDA used (Rx Ry Rz): different whenever two angles are non-zero.
    intrinsic = axis_rotation(euler[:, 0], 0) @ axis_rotation(euler[:, 1], 1) @ axis_rotation(euler[:, 2], 2)
    assert np.abs(got - intrinsic).max() > 0.5
    assert (q[:, 3] >= 0).all()


def test_quaternion_to_euler_inverts_and_handles_gimbal_lock():
    rng = np.random.default_rng(1)
    euler = np.stack([rng.uniform(-3, 3, 100), rng.uniform(-1.5, 1.5, 100), rng.uniform(-3, 3, 100)], axis=1)
    np.testing.assert_allclose(quaternion_to_euler_xyz(euler_xyz_to_quaternion(euler)), euler, atol=1e-9)
    locked = np.array([0.4, math.pi / 2, -0.3])
    back = quaternion_to_euler_xyz(euler_xyz_to_quaternion(locked))
    # Same rotation, even though roll and yaw are not unique at the lock.
    r_in = quaternion_to_matrix(torch.from_numpy(euler_xyz_to_quaternion(locked)), order="xyzw")
    r_out = quaternion_to_matrix(torch.from_numpy(euler_xyz_to_quaternion(back)), order="xyzw")
    torch.testing.assert_close(r_in, r_out, atol=1e-6, rtol=0)


def test_gripper_action_maps_to_openness():
    np.testing.assert_array_equal(gripper_action_to_openness(np.array([-1.0, 1.0, -1.0])), [0.0, 1.0, 0.0])


# ------------------------------------------------------------------ camera
def pybullet_view_matrix(eye, target, up) -> np.ndarray:
    """computeViewMatrix's gluLookAt, built from the camera axes (world -> OpenGL camera)."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    back = eye - target
    back /= np.linalg.norm(back)  # OpenGL camera +z points backwards
    right = np.cross(up, back)
    right /= np.linalg.norm(right)
    cam_up = np.cross(back, right)
    cam_to_world = np.eye(4)
    cam_to_world[:3, 0], cam_to_world[:3, 1], cam_to_world[:3, 2], cam_to_world[:3, 3] = right, cam_up, back, eye
    return np.linalg.inv(cam_to_world)


def pybullet_projection(fov_deg: float, aspect: float, near: float, far: float) -> np.ndarray:
    """computeProjectionMatrixFOV (OpenGL perspective)."""
    f = 1.0 / math.tan(math.radians(fov_deg) / 2)
    return np.array(
        [[f / aspect, 0, 0, 0], [0, f, 0, 0], [0, 0, (far + near) / (near - far), 2 * far * near / (near - far)], [0, 0, -1, 0]]
    )


def render_points(view: np.ndarray, fov: float, width: int, height: int, depth: np.ndarray) -> np.ndarray:
    """The world point seen at every pixel (column u, row v) at the given depth.

    Inverts pybullet's projection chain: pixel centre -> NDC (OpenGL's
    viewport transform: u + 0.5 = (ndc_x + 1) / 2 W, v + 0.5 = (1 - ndc_y) / 2 H)
    -> clip (w = depth) -> world.
    """
    proj = pybullet_projection(fov, width / height, 0.01, 10.0)
    v, u = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    ndc_x, ndc_y = 2 * (u + 0.5) / width - 1, 1 - 2 * (v + 0.5) / height
    z_cam = -depth
    ndc_z = (proj[2, 2] * z_cam + proj[2, 3]) / depth
    clip = np.stack([ndc_x * depth, ndc_y * depth, ndc_z * depth, depth], axis=-1)
    world = clip @ np.linalg.inv(proj @ view).T
    return world[..., :3] / world[..., 3:]


def test_standard_camera_matches_calvins_view_matrix():
    # The view matrix of CALVIN's static camera as 3DDA hard-codes it (pybullet's
    # column-major 16-tuple from the real environment).
    flat = [
        0.7232445478439331, -0.030260592699050903, 0.6899287700653076, 0.0,
        0.5141233801841736, 0.6906105875968933, -0.5086592435836792, 0.0,
        -0.46107974648475647, 0.7225935459136963, 0.5150379538536072, 0.0,
        0.21526622772216797, -0.26317155361175537, -4.399168968200684, 1.0,
    ]  # fmt: skip
    cfg = STANDARD_STATIC_CAMERA
    ours = CalvinStaticCamera.look_at(cfg["look_from"], cfg["look_at"], cfg["up_vector"], cfg["fov"], 200, 200)
    reference = CalvinStaticCamera.from_pybullet(flat, 10, 200, 200)
    np.testing.assert_allclose(ours.view_matrix, reference.view_matrix, atol=1e-6)


def test_back_projection_lands_on_the_rendered_world_points():
    rng = np.random.default_rng(2)
    eye, target, up = np.array([1.5, -2.0, 1.8]), np.array([0.1, 0.2, 0.4]), np.array([0.0, 0.3, 1.0])
    width, height, fov = 41, 31, 25.0  # odd: the principal point is a pixel centre
    view = pybullet_view_matrix(eye, target, up)
    camera = CalvinStaticCamera.from_pybullet(view.T.reshape(-1), fov, width, height)
    np.testing.assert_allclose(camera.view_matrix, CalvinStaticCamera.look_at(eye, target, up, fov, width, height).view_matrix, atol=1e-12)
    depth = rng.uniform(1.0, 4.0, (height, width))
    depth[3, 5] = 0.0  # no depth -> NaN
    expected = render_points(view, fov, width, height, np.where(depth > 0, depth, 1.0))
    cloud = camera.point_cloud(depth)
    assert cloud.shape == (3, height, width) and cloud.dtype == np.float32
    assert np.isnan(cloud[:, 3, 5]).all()
    valid = depth > 0
    np.testing.assert_allclose(cloud.transpose(1, 2, 0)[valid], expected[valid], atol=2e-6)
    # A known scene point: the look-at target, rendered at the principal point.
    d = float(np.linalg.norm(target - eye))
    one = np.full((height, width), d)
    np.testing.assert_allclose(camera.point_cloud(one)[:, height // 2, width // 2], target, atol=1e-6)


def test_camera_comes_from_the_hydra_config_when_present(tmp_path, caplog):
    split = tmp_path / "training"
    (split / ".hydra").mkdir(parents=True)
    (split / ".hydra" / "merged_config.yaml").write_text(
        "cameras:\n"
        "  static:\n"
        "    _target_: calvin_env.camera.static_camera.StaticCamera\n"
        "    fov: 12\n    width: 64\n    height: 48\n"
        "    look_from: [1.0, -2.0, 2.0]\n    look_at: [0.0, 0.0, 0.5]\n    up_vector: [0.0, 0.0, 1.0]\n"
        "  gripper:\n    fov: 75\n"
    )
    camera = load_static_camera(split)
    assert (camera.fov_deg, camera.width, camera.height) == (12.0, 64, 48)
    assert camera.source.endswith("merged_config.yaml")
    np.testing.assert_allclose(np.linalg.inv(camera.view_matrix)[:3, 3], [1.0, -2.0, 2.0], atol=1e-12)
    with caplog.at_level(logging.WARNING):
        standard = load_static_camera(tmp_path / "elsewhere")
    assert standard.source == "standard" and "standard static camera" in caplog.text


# --------------------------------------------------------- synthetic CALVIN
def write_calvin_split(root, *, h: int = 20, w: int = 24, frames: int = 14, with_ranges: bool = True):
    """A split with 14 frames, three segments and a camera config of size (h, w)."""
    rng = np.random.default_rng(3)
    split = root / "training"
    (split / "lang_annotations").mkdir(parents=True)
    (split / ".hydra").mkdir()
    (split / ".hydra" / "merged_config.yaml").write_text(
        f"cameras:\n  static:\n    fov: 10\n    width: {w}\n    height: {h}\n"
        f"    look_from: {list(STANDARD_STATIC_CAMERA['look_from'])}\n"
        f"    look_at: {list(STANDARD_STATIC_CAMERA['look_at'])}\n"
        f"    up_vector: {list(STANDARD_STATIC_CAMERA['up_vector'])}\n"
    )
    robot = np.zeros((frames, 15))
    robot[:, :3] = rng.uniform(-0.3, 0.3, (frames, 3))
    robot[:, 3:6] = np.stack([rng.uniform(-3, 3, frames), rng.uniform(-1.2, 1.2, frames), rng.uniform(-3, 3, frames)], 1)
    robot[:, 6] = 0.08
    robot[:, 14] = 1.0
    robot[3:, 14] = -1.0  # closes at frame 3 (inside segment 0: frames 0..5)
    robot[8:, 14] = 1.0  # opens at frame 8 (inside segment 1: frames 6..10)
    rgbs = rng.integers(0, 256, (frames, h, w, 3), dtype=np.uint8)
    depths = rng.uniform(3.5, 5.0, (frames, h, w)).astype(np.float32)
    for i in range(frames):
        np.savez(
            split / f"episode_{i:07d}.npz",
            rgb_static=rgbs[i], depth_static=depths[i], robot_obs=robot[i], scene_obs=np.full(24, float(i)),
            actions=np.concatenate([robot[i, :6], robot[i, 14:15]]), rel_actions=np.zeros(7),
            rgb_gripper=np.zeros((8, 8, 3), np.uint8), depth_gripper=np.zeros((8, 8), np.float32),
        )  # fmt: skip
    annotations = {
        "info": {"indx": [(0, 5), (6, 10), (11, 13)], "episodes": []},
        "language": {
            "ann": ["pull the drawer open", "grasp the red block on the slider", "open the drawer again"],
            "task": ["open_drawer", "lift_red_block_slider", "open_drawer"],
            "emb": np.zeros((3, 1, 384), np.float32),
        },
    }
    np.save(split / "lang_annotations" / "auto_lang_ann.npy", annotations, allow_pickle=True)
    if with_ranges:
        np.save(split / "ep_start_end_ids.npy", np.array([[0, 10], [11, 13]]))
    return split, robot, rgbs, depths


def test_language_segments_map_to_frame_ranges_and_tasks(tmp_path):
    split, *_ = write_calvin_split(tmp_path)
    segments = read_language_segments(split)
    assert [(s.start, s.end, s.task) for s in segments] == [(0, 5, "open_drawer"), (6, 10, "lift_red_block_slider"), (11, 13, "open_drawer")]
    assert segments[1].instruction == "grasp the red block on the slider" and segments[1].num_frames == 5


def test_convert_calvin_builds_one_episode_per_segment(tmp_path):
    split, robot, rgbs, depths = write_calvin_split(tmp_path)
    summary = convert_calvin(tmp_path, tmp_path / "store", tasks=["open drawer", "lift slider"], demos_per_task=5)
    assert summary.per_task == {"open_drawer": 2, "lift_red_block_slider": 1}
    assert any("fewer than the 5 asked" in w for w in summary.warnings)
    store = EpisodeStore.open(tmp_path / "store")
    by_index = {store[i].meta["annotation_index"]: store[i] for i in range(len(store))}
    camera = load_static_camera(split)
    for index, (start, end) in enumerate([(0, 5), (6, 10), (11, 13)]):
        ep = by_index[index]
        frames = np.arange(start, end + 1)
        assert ep.num_frames == len(frames) and ep.cameras == ["static"]
        np.testing.assert_array_equal(ep.rgb[:, 0], rgbs[frames].transpose(0, 3, 1, 2))
        np.testing.assert_allclose(ep.proprio[:, :3], robot[frames, :3], atol=1e-6)
        np.testing.assert_allclose(ep.proprio[:, 3:7], euler_xyz_to_quaternion(robot[frames, 3:6]), atol=1e-6)
        np.testing.assert_array_equal(ep.proprio[:, 7], (robot[frames, 14] > 0).astype(np.float32))
        np.testing.assert_allclose(ep.action[:-1], ep.proprio[1:], atol=0)
        for t, f in enumerate(frames):
            np.testing.assert_allclose(ep.pcd[t, 0], camera.point_cloud(depths[f]), atol=1e-6)
        assert ep.meta["initial_scene_obs"] == [float(start)] * 24
    # Segment 0 ends at frame 5 inside recording [0, 10]: its last target is frame 6's pose.
    np.testing.assert_allclose(by_index[0].action[-1, :3], robot[6, :3], atol=1e-6)
    # Segment 1 ends at 10, where the recording ends: the pose is held.
    np.testing.assert_allclose(by_index[1].action[-1], by_index[1].proprio[-1], atol=0)
    # Keyframes: gripper changes (frame 3 -> index 3; frame 8 -> index 2 of segment 1) and the last frame.
    np.testing.assert_array_equal(by_index[0].keyframes, [3, 5])
    np.testing.assert_array_equal(by_index[1].keyframes, [2, 4])
    np.testing.assert_array_equal(by_index[2].keyframes, [2])
    assert by_index[1].task == "lift_red_block_slider" and by_index[1].meta["paper_label"] == "lift slider"
    assert by_index[1].instruction == "grasp the red block on the slider"


def test_demos_per_task_keeps_the_first_segments(tmp_path):
    write_calvin_split(tmp_path)
    convert_calvin(tmp_path, tmp_path / "store", tasks=["open_drawer"], demos_per_task=1)
    store = EpisodeStore.open(tmp_path / "store")
    assert len(store) == 1 and store[0].meta["annotation_index"] == 0


def test_unknown_task_lists_the_known_ones():
    with pytest.raises(ValueError, match="lift slider") as info:
        resolve_tasks(["lift block"])
    assert "lift_red_block_slider" in str(info.value) and "turn_off_led" in str(info.value)
    assert resolve_tasks(["push block", "close_drawer"]) == {"push_red_block_left": "push block", "close_drawer": "close_drawer"}
    assert set(PAPER_TASK_IDS.values()) <= set(resolve_tasks(list(PAPER_TASK_IDS)))


def test_bad_frames_name_the_file_and_key(tmp_path):
    path = tmp_path / "episode_0000001.npz"
    np.savez(path, rgb_static=np.zeros((4, 4, 3), np.uint8), depth_static=np.zeros((4, 4), np.float32), robot_obs=np.zeros(15), scene_obs=np.zeros(24))
    with pytest.raises(ValueError, match=r"episode_0000001\.npz: key 'actions' missing"):
        read_calvin_frame(path)
    np.savez(path, rgb_static=np.zeros((4, 4, 3), np.uint8), depth_static=np.zeros((4, 4), np.float32), robot_obs=np.zeros(14), scene_obs=np.zeros(24), actions=np.zeros(7))
    with pytest.raises(ValueError, match=r"'robot_obs' should have shape \(15,\)"):
        read_calvin_frame(path)


class _Exploit:
    def __reduce__(self):
        return (print, ("pwned",))


def test_annotation_file_with_foreign_globals_is_refused(tmp_path):
    split = tmp_path / "training"
    (split / "lang_annotations").mkdir(parents=True)
    arr = np.empty((), dtype=object)
    arr[()] = {"info": {"indx": [(0, 1)]}, "language": {"ann": [_Exploit()], "task": ["open_drawer"]}}
    np.save(split / "lang_annotations" / "auto_lang_ann.npy", arr, allow_pickle=True)
    with pytest.raises(UnsafePickleError, match="builtins.print"):
        read_language_segments(split)


def test_cli_convert_calvin(tmp_path):
    from patchalign.cli import main

    write_calvin_split(tmp_path)
    rc = main(["convert", "calvin", str(tmp_path), "--out", str(tmp_path / "store"), "--tasks", "open_drawer", "--demos-per-task", "150"])
    assert rc == 0 and len(EpisodeStore.open(tmp_path / "store")) == 2
