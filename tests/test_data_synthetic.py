"""Synthetic box scenes: exact geometry, task semantics, store generation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from patchalign.data import EpisodeDataset, EpisodeStore, SamplerConfig, make_synthetic_episode, make_synthetic_store
from patchalign.data.synthetic import (
    BACKGROUND_COLOUR,
    FACE_SHADE,
    GRIPPER_COLOUR,
    GRIPPER_HALF,
    PALETTE,
    TABLE_COLOURS,
    TARGET_HEIGHT_ABOVE_BOX,
    Box,
)
from patchalign.geometry import project_to_pixels, quaternion_to_matrix


def _boxes(ep) -> list[Box]:
    return [Box(b["colour"], tuple(b["center"]), tuple(b["half_size"])) for b in ep.meta["boxes"]]


@pytest.fixture(scope="module")
def episode():
    return make_synthetic_episode(np.random.default_rng(11), task="reach_green", image_size=96, cameras=("front", "left"))


@pytest.mark.parametrize("task", ["reach_red", "reach_green", "reach_blue", "reach_purple"])
def test_instruction_names_the_target_colour(task: str) -> None:
    ep = make_synthetic_episode(np.random.default_rng(0), task=task, num_boxes=4)
    colour = task.split("_")[1]
    assert ep.instruction == f"move the gripper to the {colour} box"
    assert ep.meta["target_colour"] == colour and ep.meta["boxes"][0]["colour"] == colour
    colours = [b["colour"] for b in ep.meta["boxes"]]
    assert len(colours) == 4 == len(set(colours))
    with pytest.raises(ValueError, match="reach_<colour>"):
        make_synthetic_episode(np.random.default_rng(0), task="reach_mauve")


def test_box_top_faces_are_where_the_boxes_were_placed(episode) -> None:
    """Project points of every top face; the cloud must find the face there (or something nearer)."""
    checked_target_centre = False
    for cam in range(episode.num_cameras):
        intr = torch.from_numpy(episode.intrinsics[cam])
        extr = torch.from_numpy(episode.extrinsics[0, cam])
        for b, box in enumerate(_boxes(episode)):
            top = box.top_center
            hx, hy, _ = box.half_size
            points = [top] + [top + [sx * 0.7 * hx, sy * 0.7 * hy, 0.0] for sx in (-1, 1) for sy in (-1, 1)]
            uv, z = project_to_pixels(torch.tensor(np.stack(points))[None], intr, extr)
            for k, ((u, v), depth_expected) in enumerate(zip(uv[0].numpy(), z[0].numpy())):
                col, row = int(round(u)), int(round(v))
                assert 0 <= col < 96 and 0 <= row < 96
                depth = episode.depth[0, cam, row, col]
                xyz = episode.pcd[0, cam, :, row, col]
                colour = tuple(episode.rgb[0, cam, :, row, col])
                if colour == PALETTE[box.colour]:  # the top face (full brightness)
                    assert abs(xyz[2] - top[2]) < 1e-4  # on the plane of the top face
                    assert np.all(np.abs(xyz[:2] - box.center) <= np.array([hx, hy]) + 1e-4)
                    assert np.linalg.norm(xyz - points[k]) < 0.01  # within a pixel's footprint
                    assert abs(depth - depth_expected) < 0.01
                    checked_target_centre |= b == 0 and k == 0
                else:
                    assert depth < depth_expected - 1e-3, f"box {box.colour} should be visible at pixel {(row, col)}"
    assert checked_target_centre


def test_every_valid_point_lies_on_the_surface_of_its_colour(episode) -> None:
    boxes = _boxes(episode)
    for f in (0, episode.num_frames - 1):
        for cam in range(episode.num_cameras):
            xyz = episode.pcd[f, cam].reshape(3, -1).T.astype(np.float64)
            rgb = episode.rgb[f, cam].reshape(3, -1).T.astype(np.int64)
            valid = np.isfinite(xyz).all(axis=1)
            assert np.array_equal(valid, episode.depth[f, cam].reshape(-1) > 0)
            tcp = episode.proprio[f, :3].astype(np.float64)
            in_gripper = np.all(np.abs(xyz - tcp) <= GRIPPER_HALF + 1e-4, axis=1)
            on_table = np.abs(xyz[:, 2]) < 1e-4
            explained = np.zeros(len(xyz), dtype=bool)
            for box in boxes:
                # Above the table plane: a table point may touch a box's base edge.
                inside = np.all((xyz >= box.lower - 1e-4) & (xyz <= box.upper + 1e-4), axis=1) & ~in_gripper & (xyz[:, 2] > 1e-4)
                shades = np.array([np.rint(np.asarray(PALETTE[box.colour]) * s) for s in FACE_SHADE])
                matches = (rgb[inside][:, None, :] == shades[None]).all(axis=-1).any(axis=1)
                assert matches.all(), f"points inside the {box.colour} box have other colours"
                explained |= inside
            assert (rgb[in_gripper & valid] == GRIPPER_COLOUR).all()
            table = on_table & ~explained & ~in_gripper
            assert np.isin(rgb[table][:, 0], [c[0] for c in TABLE_COLOURS]).all()
            explained |= table | in_gripper
            assert explained[valid].all(), "a valid point lies on no surface of the scene"
            # The background (no depth) is the only invalid region.
            assert (rgb[~valid] == BACKGROUND_COLOUR).all()


def test_some_background_pixels_are_invalid(episode) -> None:
    front = episode.depth[:, 0]
    fraction = float((front == 0).mean())
    assert 0.01 < fraction < 0.4
    assert np.isnan(episode.pcd[:, 0][np.broadcast_to((front == 0)[:, None], episode.pcd[:, 0].shape)]).all()


def test_cloud_reprojects_to_its_own_pixels(episode) -> None:
    cam = 1
    xyz = torch.from_numpy(episode.pcd[3, cam].reshape(3, -1).T.astype(np.float64))
    valid = torch.isfinite(xyz).all(dim=1)
    uv, z = project_to_pixels(xyz[valid][None], torch.from_numpy(episode.intrinsics[cam]), torch.from_numpy(episode.extrinsics[3, cam]))
    rows, cols = np.nonzero(np.isfinite(episode.pcd[3, cam, 0]))
    np.testing.assert_allclose(uv[0, :, 0].numpy(), cols, atol=1e-3)
    np.testing.assert_allclose(uv[0, :, 1].numpy(), rows, atol=1e-3)
    np.testing.assert_allclose(z[0].numpy(), episode.depth[3, cam][rows, cols], rtol=1e-5)


def test_gripper_path_reaches_above_the_target_and_closes(episode) -> None:
    t = episode.num_frames
    target = _boxes(episode)[0].top_center + [0, 0, TARGET_HEIGHT_ABOVE_BOX]
    np.testing.assert_allclose(episode.proprio[-2:, :3], np.stack([target, target]), atol=1e-6)
    np.testing.assert_allclose(episode.meta["target_position"], target, atol=1e-9)
    assert episode.proprio[: t - 2, 7].tolist() == [1.0] * (t - 2) and episode.proprio[t - 2 :, 7].tolist() == [0.0, 0.0]
    assert episode.keyframes.tolist() == [t - 2, t - 1]
    np.testing.assert_array_equal(episode.action[:-1], episode.proprio[1:])
    np.testing.assert_array_equal(episode.action[-1], episode.proprio[-1])
    # Pointing down: the gripper's z axis is the world's -z, yaw is small.
    rot = quaternion_to_matrix(torch.from_numpy(episode.proprio[:, 3:7]).double(), order="xyzw")
    np.testing.assert_allclose(rot[:, :, 2].numpy(), np.tile([0.0, 0.0, -1.0], (t, 1)), atol=1e-6)
    yaw = np.arctan2(rot[0, 1, 0].item(), rot[0, 0, 0].item())
    assert abs(yaw) <= 0.3 + 1e-6


def test_keyframe_mode_keeps_start_and_close_frames() -> None:
    dense = make_synthetic_episode(np.random.default_rng(4), num_frames=8)
    sparse = make_synthetic_episode(np.random.default_rng(4), num_frames=8, mode="keyframe")
    assert sparse.num_frames == 2 and sparse.keyframes is None
    np.testing.assert_array_equal(sparse.proprio, dense.proprio[[0, 6]])
    np.testing.assert_array_equal(sparse.action, dense.proprio[[6, 7]])  # the next keyframe's pose
    np.testing.assert_array_equal(sparse.rgb, dense.rgb[[0, 6]])


def test_episode_is_deterministic_in_its_seed() -> None:
    a = make_synthetic_episode(np.random.default_rng(3))
    b = make_synthetic_episode(np.random.default_rng(3))
    c = make_synthetic_episode(np.random.default_rng(4))
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.pcd, b.pcd)
    assert not np.array_equal(a.proprio, c.proprio)


def test_store_generation_is_reproducible_and_resumable(tmp_path: Path) -> None:
    # (No wall-time bound here: speed belongs in benchmarks/, and a loaded machine failed one.)
    store = make_synthetic_store(tmp_path / "s", episodes=8, image_size=64, seed=2)
    assert len(store) == 8 and store.tasks == ["reach_blue", "reach_green", "reach_red"]
    assert [store.episode_meta(i).task for i in range(4)] == ["reach_red", "reach_green", "reach_blue", "reach_red"]
    ep = store[5]
    again = make_synthetic_episode(np.random.default_rng(ep.seed), task=ep.task, seed=ep.seed, include_depth=False)
    np.testing.assert_array_equal(ep.rgb, again.rgb)
    np.testing.assert_array_equal(ep.pcd, again.pcd)
    more = make_synthetic_store(tmp_path / "s", episodes=10, image_size=64, seed=2, exist_ok=True)
    assert len(more) == 10 and len({(m.task, m.seed) for m in map(more.episode_meta, range(10))}) == 10


def test_depth_only_store_gives_the_same_cloud(tmp_path: Path) -> None:
    store = make_synthetic_store(tmp_path / "d", episodes=2, include_pcd=False, include_depth=True)
    assert not store.episode_meta(0).has_pcd
    first = store[0]
    reference = make_synthetic_episode(np.random.default_rng(first.seed), task=first.task)
    np.testing.assert_allclose(first.pcd, reference.pcd, atol=1e-5, equal_nan=True)
    sample = EpisodeDataset(store, SamplerConfig(mode="keypose"))[0]
    assert (sample["episode"], sample["frame"]) == (0, 0)
    np.testing.assert_allclose(sample["pcd"].numpy(), reference.pcd[0], atol=1e-5, equal_nan=True)


def test_keypose_sample_targets_the_box(tmp_path: Path) -> None:
    store = make_synthetic_store(tmp_path / "k", episodes=3, num_frames=6)
    ds = EpisodeDataset(store, SamplerConfig(mode="keypose"))
    assert len(ds) == 6  # decisions at frame 0 and at the close frame, per episode
    first = ds[0]
    assert first["frame"] == 0
    meta = store.episode_meta(first["episode"])
    np.testing.assert_allclose(first["action"][0, :3].numpy(), meta.meta["target_position"], atol=1e-6)
    assert first["action"][0, 7].item() == 0.0  # close at the target
    assert first["instruction"] == f"move the gripper to the {meta.meta['target_colour']} box"
