"""EpisodeDataset targets, history, cameras, batching, splits, EpochSampler, augmentation."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
import torch

from patchalign.data import (
    Episode,
    EpisodeDataset,
    EpisodeStore,
    EpochSampler,
    RandomRescale,
    SamplerConfig,
    collate_samples,
    random_rescale,
    rescale_rgb_pcd,
    split_episodes,
)

T = 6
ANGLE_STEP = 0.2  # rad of yaw per frame


def _yaw_quaternion(angle: float) -> list[float]:
    return [0.0, 0.0, np.sin(angle / 2), np.cos(angle / 2)]  # xyzw


def _proprio(num_frames: int = T) -> np.ndarray:
    """Frame t: xyz (t, 10t, 100t) cm, yaw 0.2 t, gripper closes at frame 2."""
    rows = [[0.01 * t, 0.1 * t, 1.0 * t, *_yaw_quaternion(ANGLE_STEP * t), 1.0 if t < 2 else 0.0] for t in range(num_frames)]
    return np.asarray(rows, dtype=np.float32)


def hand_episode(*, keyframes: list[int] | None = (2, 5), num_frames: int = T, cameras=("a", "b", "c"), seed: int = 0, task: str = "t0") -> Episode:
    """Dense episode whose action (commanded) differs from the next proprio by +1 mm in x."""
    rng = np.random.default_rng(seed)
    proprio = _proprio(num_frames)
    action = np.concatenate([proprio[1:], proprio[-1:]]).copy()
    action[:, 0] += 0.001
    ncam, h, w = len(cameras), 6, 8
    pcd = rng.normal(size=(num_frames, ncam, 3, h, w)).astype(np.float32)
    pcd[:, :, :, 1, 1] = np.nan
    return Episode(
        rgb=rng.integers(0, 256, size=(num_frames, ncam, 3, h, w), dtype=np.uint8),
        pcd=pcd,
        proprio=proprio,
        action=action,
        instruction=f"instruction {seed}",
        task=task,
        cameras=list(cameras),
        seed=seed,
        keyframes=None if keyframes is None else np.asarray(keyframes, dtype=np.int64),
    )


@pytest.fixture
def store(tmp_path: Path) -> EpisodeStore:
    store = EpisodeStore.create(tmp_path / "store")
    store.write_episode(hand_episode())
    return store


def _samples(ds: EpisodeDataset) -> dict[int, dict]:
    return {ds[i]["frame"]: ds[i] for i in range(len(ds))}


# -------------------------------------------------------------- targets
def test_keypose_dense_store_targets_next_keyframe(store: EpisodeStore) -> None:
    ep = store[0]
    ds = EpisodeDataset(store, SamplerConfig(mode="keypose"))
    samples = _samples(ds)
    # Decisions at the first frame and at keyframe 2; keyframe 5 is the end.
    assert sorted(samples) == [0, 2]
    np.testing.assert_array_equal(samples[0]["action"].numpy(), ep.action[[1]])  # commanded into keyframe 2
    np.testing.assert_array_equal(samples[2]["action"].numpy(), ep.action[[4]])  # into keyframe 5
    assert samples[0]["action"].shape == (1, 8)


def test_keypose_keyframe_only_store_uses_action_of_each_frame(tmp_path: Path) -> None:
    store = EpisodeStore.create(tmp_path / "s")
    store.write_episode(hand_episode(keyframes=None, num_frames=3))
    ep = store[0]
    samples = _samples(EpisodeDataset(store, SamplerConfig(mode="keypose")))
    assert sorted(samples) == [0, 1, 2]
    for t in range(3):
        np.testing.assert_array_equal(samples[t]["action"].numpy(), ep.action[[t]])


def test_gripper_history_is_padded_with_frame_zero(store: EpisodeStore) -> None:
    p = store[0].proprio
    samples = _samples(EpisodeDataset(store, SamplerConfig(mode="trajectory", horizon=2, nhist=4)))
    np.testing.assert_array_equal(samples[0]["gripper_history"].numpy(), p[[0, 0, 0, 0]])
    np.testing.assert_array_equal(samples[2]["gripper_history"].numpy(), p[[0, 0, 1, 2]])
    np.testing.assert_array_equal(samples[4]["gripper_history"].numpy(), p[[1, 2, 3, 4]])


def test_trajectory_targets_are_next_poses_padded_with_last(store: EpisodeStore) -> None:
    p = store[0].proprio
    samples = _samples(EpisodeDataset(store, SamplerConfig(mode="trajectory", horizon=3)))
    assert sorted(samples) == [0, 1, 2, 3, 4]  # the last frame has no future
    np.testing.assert_array_equal(samples[1]["action"].numpy(), p[[2, 3, 4]])
    np.testing.assert_array_equal(samples[4]["action"].numpy(), p[[5, 5, 5]])
    strided = EpisodeDataset(store, SamplerConfig(mode="trajectory", horizon=3, frame_stride=2))
    assert [strided.sample_location(i)[1] for i in range(len(strided))] == [0, 2, 4]


def test_commanded_trajectory_targets_are_the_action_rows_of_this_and_later_steps(store: EpisodeStore) -> None:
    a, p = store[0].action, store[0].proprio
    cfg = SamplerConfig(mode="trajectory", horizon=3, trajectory_target="commanded")
    samples = _samples(EpisodeDataset(store, cfg))
    # action[t] is commanded by the step taken at frame t: it aims at the pose of frame t + 1.
    np.testing.assert_array_equal(samples[1]["action"].numpy(), a[[1, 2, 3]])
    np.testing.assert_array_equal(samples[4]["action"].numpy(), a[[4, 5, 5]])
    measured = _samples(EpisodeDataset(store, SamplerConfig(mode="trajectory", horizon=3)))
    np.testing.assert_allclose(samples[1]["action"].numpy() - measured[1]["action"].numpy(),
                               np.tile([0.001, 0, 0, 0, 0, 0, 0, 0], (3, 1)), atol=1e-6)
    assert not np.array_equal(a[[1, 2, 3]], p[[2, 3, 4]])


def test_commanded_target_refuses_a_store_of_measured_targets(tmp_path: Path) -> None:
    store = EpisodeStore.create(tmp_path / "store")
    episode = hand_episode()
    episode.meta = {"action_target": "next_pose"}
    store.write_episode(episode)
    with pytest.raises(ValueError, match="--action-target commanded"):
        EpisodeDataset(store, SamplerConfig(mode="trajectory", horizon=3, trajectory_target="commanded"))


def _expected_resampled(p: np.ndarray, times: list[float], openness: list[float]) -> np.ndarray:
    rows = []
    for s, o in zip(times, openness):
        lo = min(int(np.floor(s)), len(p) - 2)
        f = s - lo
        xyz = p[lo, :3] * (1 - f) + p[lo + 1, :3] * f
        # Yaw-only path: slerp is linear in the angle.
        angle = 2 * np.arctan2(p[lo, 5], p[lo, 6]) * (1 - f) + 2 * np.arctan2(p[lo + 1, 5], p[lo + 1, 6]) * f
        rows.append([*xyz, *_yaw_quaternion(angle), o])
    return np.asarray(rows)


def test_trajectory_to_keyframe_resamples_to_the_keyframe(store: EpisodeStore) -> None:
    p = store[0].proprio.astype(np.float64)
    cfg = SamplerConfig(mode="trajectory", horizon=4, trajectory_to_keyframe=True)
    samples = _samples(EpisodeDataset(store, cfg))
    # Frame 0 -> keyframe 2: path p0, p1, p2 at times 0.5, 1, 1.5, 2 (t = 0 dropped).
    got0 = samples[0]["action"].numpy()
    assert got0.shape == (4, 8)
    np.testing.assert_allclose(got0, _expected_resampled(p[0:3], [0.5, 1.0, 1.5, 2.0], [1, 1, 0, 0]), atol=1e-6)
    np.testing.assert_array_equal(got0[-1], store[0].proprio[2])
    # Frame 4 -> keyframe 5: a two-frame path at quarter steps.
    got4 = samples[4]["action"].numpy()
    np.testing.assert_allclose(got4, _expected_resampled(p[4:6], [0.25, 0.5, 0.75, 1.0], [0, 0, 0, 0]), atol=1e-6)
    np.testing.assert_array_equal(got4[-1], store[0].proprio[5])
    norms = np.linalg.norm(got0[:, 3:7], axis=-1)
    np.testing.assert_allclose(norms, 1.0, atol=1e-6)


# -------------------------------------------------------------- images
def test_camera_selection_picks_the_named_cameras_in_order(store: EpisodeStore) -> None:
    ep = store[0]
    ds = EpisodeDataset(store, SamplerConfig(mode="keypose", cameras=("c", "a")))
    sample = ds[1]
    t = sample["frame"]
    np.testing.assert_allclose(sample["rgb"].numpy(), ep.rgb[t][[2, 0]] / 255.0, atol=1e-7)
    np.testing.assert_array_equal(sample["pcd"].numpy(), ep.pcd[t][[2, 0]])
    assert sample["rgb"].dtype == torch.float32 and sample["pcd"].dtype == torch.float32
    with pytest.raises(ValueError, match=r"available: \['a', 'b', 'c'\]"):
        EpisodeDataset(store, SamplerConfig(cameras=("front",)))


def test_resize_keeps_pcd_values_unblended(store: EpisodeStore) -> None:
    ep = store[0]
    ds = EpisodeDataset(store, SamplerConfig(mode="keypose", image_size=4, cameras=("b",)))
    sample = ds[0]
    assert sample["rgb"].shape == (1, 3, 4, 4) and sample["pcd"].shape == (1, 3, 4, 4)
    assert 0.0 <= float(sample["rgb"].min()) and float(sample["rgb"].max()) <= 1.0
    source = ep.pcd[sample["frame"], 1].reshape(3, -1).T  # (H*W, 3)
    for point in sample["pcd"][0].reshape(3, -1).T.numpy():
        if np.isnan(point).all():
            continue
        assert np.any(np.all(source == point, axis=1)), "resized pcd contains a point that is not a source pixel"


def test_mixed_image_sizes_are_refused_without_image_size(tmp_path: Path) -> None:
    store = EpisodeStore.create(tmp_path / "s")
    store.write_episode(hand_episode())
    ep = hand_episode(seed=1)
    ep.rgb, ep.pcd = ep.rgb[..., :4], ep.pcd[..., :4]
    store.write_episode(ep)
    with pytest.raises(ValueError, match="different"):
        EpisodeDataset(store, SamplerConfig())
    assert len(EpisodeDataset(store, SamplerConfig(image_size=4))) == 4


# ------------------------------------------------------------- batching
def test_collate_stacks_tensors_and_keeps_strings(store: EpisodeStore) -> None:
    ds = EpisodeDataset(store, SamplerConfig(mode="trajectory", horizon=5))
    batch = collate_samples([ds[i] for i in range(3)])
    assert batch["rgb"].shape == (3, 3, 3, 6, 8) and batch["pcd"].shape == (3, 3, 3, 6, 8)
    assert batch["gripper_history"].shape == (3, 3, 8) and batch["action"].shape == (3, 5, 8)
    assert batch["instruction"] == ["instruction 0"] * 3 and batch["task"] == ["t0"] * 3
    assert batch["frame"].tolist() == [0, 1, 2] and batch["episode"].dtype == torch.int64
    with pytest.raises(ValueError, match="keys"):
        collate_samples([ds[0], {"rgb": ds[0]["rgb"]}])


def test_dataloader_workers_with_epoch_sampler(tmp_path: Path) -> None:
    store = EpisodeStore.create(tmp_path / "s")
    for seed in range(2):
        store.write_episode(hand_episode(seed=seed))
    ds = EpisodeDataset(store, SamplerConfig(mode="trajectory", horizon=2))
    sampler = EpochSampler(len(ds), seed=3)
    loader = torch.utils.data.DataLoader(ds, batch_size=4, sampler=sampler, collate_fn=collate_samples, num_workers=2)
    batches = list(itertools.islice(iter(loader), 3))
    order = list(itertools.islice(iter(EpochSampler(len(ds), seed=3)), 12))
    expected = collate_samples([ds[i] for i in order])
    got_rgb = torch.cat([b["rgb"] for b in batches])
    torch.testing.assert_close(got_rgb, expected["rgb"], rtol=0, atol=0)
    assert torch.cat([b["frame"] for b in batches]).tolist() == expected["frame"].tolist()


def test_dataset_pickles_for_spawned_workers(store: EpisodeStore) -> None:
    import pickle

    ds = EpisodeDataset(store, SamplerConfig(mode="trajectory", horizon=2))
    before = ds[3]  # opens zarr groups and caches arrays
    clone = pickle.loads(pickle.dumps(ds))
    after = clone[3]
    torch.testing.assert_close(after["pcd"], before["pcd"], equal_nan=True, rtol=0, atol=0)
    torch.testing.assert_close(after["action"], before["action"], rtol=0, atol=0)


# ---------------------------------------------------------- config checks
@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"mode": "keyposes"}, "mode"),
        ({"mode": "keypose", "horizon": 4}, "horizon must be 1 in keypose"),
        ({"mode": "trajectory", "horizon": 0}, "horizon"),
        ({"nhist": 0}, "nhist"),
        ({"trajectory_to_keyframe": True}, "trajectory_to_keyframe needs"),
        ({"frame_stride": 2}, "frame_stride applies to trajectory"),
        ({"cameras": "front"}, "list of names"),
        ({"cameras": ("a", "a")}, "distinct"),
        ({"image_size": 0}, "image_size"),
        ({"trajectory_target": "setpoint"}, "trajectory_target must be one of"),
        ({"trajectory_target": "commanded"}, "needs mode='trajectory'"),
    ],
)
def test_sampler_config_rejects_bad_values(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        SamplerConfig(**kwargs)


# -------------------------------------------------------------- splitting
def test_split_is_per_task_deterministic_and_keeps_train(tmp_path: Path) -> None:
    store = EpisodeStore.create(tmp_path / "s")
    tasks = ["a"] * 5 + ["b"] * 1 + ["c"] * 4
    for seed, task in enumerate(tasks):
        store.write_episode(hand_episode(seed=seed, task=task, num_frames=3, keyframes=None))
    train, val = split_episodes(store, 0.4, seed=7)
    assert (train, val) == split_episodes(store, 0.4, seed=7)
    assert sorted(train + val) == list(range(10)) and not set(train) & set(val)
    val_tasks = [tasks[i] for i in val]
    assert val_tasks.count("a") == 2 and val_tasks.count("b") == 0 and val_tasks.count("c") == 2
    assert {tasks[i] for i in train} == {"a", "b", "c"}
    assert split_episodes(store, 0.4, seed=8) != (train, val) or split_episodes(store, 0.4, seed=9) != (train, val)
    assert split_episodes(store, 0.0) == (list(range(10)), [])


# ----------------------------------------------------------- EpochSampler
def test_epoch_sampler_resume_continues_the_exact_sequence() -> None:
    full = list(itertools.islice(iter(EpochSampler(10, seed=5)), 37))
    first = EpochSampler(10, seed=5)
    it = iter(first)
    head = [next(it) for _ in range(23)]
    state = first.state_dict()
    assert state["epoch"] == 2 and state["position"] == 3
    resumed = EpochSampler(10, seed=5)
    resumed.load_state_dict(state)
    tail = list(itertools.islice(iter(resumed), 14))
    assert head + tail == full
    # state_after(k) is the state of a sampler that yielded k indices.
    assert EpochSampler(10, seed=5).state_after(23) == state
    # Each epoch is a permutation, and epochs differ.
    assert sorted(full[:10]) == list(range(10)) and full[:10] != full[10:20]


def test_epoch_sampler_refuses_a_foreign_state() -> None:
    state = EpochSampler(10, seed=5).state_dict()
    with pytest.raises(ValueError, match="seed"):
        EpochSampler(10, seed=6).load_state_dict(state)
    with pytest.raises(ValueError, match="n=10"):
        EpochSampler(11, seed=5).load_state_dict(state)


@pytest.mark.parametrize("n, world_size, drop_last", [(12, 4, True), (13, 4, True), (13, 4, False), (7, 3, False)])
def test_epoch_sampler_shards_are_disjoint_equal_and_cover(n: int, world_size: int, drop_last: bool) -> None:
    for epoch in range(2):
        shards = []
        for rank in range(world_size):
            s = EpochSampler(n, seed=1, drop_last=drop_last, rank=rank, world_size=world_size)
            s.load_state_dict({"epoch": epoch, "position": 0})
            shards.append(list(itertools.islice(iter(s), s.epoch_length)))
        assert len({len(x) for x in shards}) == 1
        flat = [i for shard in shards for i in shard]
        if drop_last:
            assert len(set(flat)) == len(flat) == (n // world_size) * world_size
        else:
            assert set(flat) == set(range(n)) and len(flat) == -(-n // world_size) * world_size
            # Padding repeats at most world_size - 1 indices.
            assert len(flat) - len(set(flat)) < world_size
        single = EpochSampler(n, seed=1)
        single.load_state_dict({"epoch": epoch, "position": 0})
        permutation = list(itertools.islice(iter(single), n))
        if drop_last:
            assert set(flat) == set(permutation[: len(flat)])


# ------------------------------------------------------------- augmentation
def _coded_images(b: int = 3, ncam: int = 2, h: int = 20, w: int = 20) -> tuple[torch.Tensor, torch.Tensor]:
    """xyz = (u / w, v / h, 0.5 + camera) and colour = the same numbers."""
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    pcd = torch.empty(b, ncam, 3, h, w)
    pcd[:, :, 0], pcd[:, :, 1] = u / w, v / h
    for c in range(ncam):
        pcd[:, c, 2] = 0.25 * (c + 1)
    rgb = pcd.clone()
    pcd[:, :, :, 5:8, 5:9] = float("nan")  # a hole with no depth
    return rgb, pcd


def test_rescale_keeps_colour_and_xyz_aligned() -> None:
    rgb, pcd = _coded_images()
    out_rgb, out_pcd = rescale_rgb_pcd(rgb, pcd, [0.8, 1.2, 1.25])
    assert out_rgb.shape == rgb.shape and out_pcd.shape == pcd.shape
    valid = ~torch.isnan(out_pcd)
    # Nearest-neighbour xyz vs bilinear colour: at most half an input pixel
    # apart (1 / 20 per pixel), so a one-pixel misalignment would fail.
    assert float((out_rgb - out_pcd)[valid].abs().max()) <= 0.5 / 20 + 1e-5
    assert not torch.equal(out_rgb[1], rgb[1])  # it did rescale


def test_rescale_matches_the_hand_computed_mapping() -> None:
    rgb, pcd = _coded_images(b=2)
    _, out_pcd = rescale_rgb_pcd(rgb, pcd, [1.2, 0.8])
    # s = 1.2: 20 -> 24 pixels, centre crop offset 2; nearest source floor((i + 2 + 0.5) * 20 / 24).
    src = [int(np.floor((i + 2 + 0.5) * 20 / 24)) for i in range(20)]
    expected = pcd[0][:, :, src][:, :, :, src]
    torch.testing.assert_close(out_pcd[0], expected, equal_nan=True, rtol=0, atol=0)
    # s = 0.8: 20 -> 16 pixels, padded by 2 on each side with NaN (pcd) / 0 (rgb).
    out_rgb, out_pcd = rescale_rgb_pcd(rgb, pcd, [1.0, 0.8])
    assert torch.isnan(out_pcd[1, :, :, :2]).all() and torch.isnan(out_pcd[1, :, :, :, -2:]).all()
    assert (out_rgb[1, :, :, :2] == 0).all() and (out_rgb[1, :, :, :, -2:] == 0).all()
    torch.testing.assert_close(out_pcd[0], pcd[0], equal_nan=True)  # s = 1 is the identity


def test_rescale_keeps_invalid_pixels_invalid() -> None:
    rgb, pcd = _coded_images()
    for scale in (0.75, 0.9, 1.1, 1.25):
        _, out = rescale_rgb_pcd(rgb, pcd, [scale] * 3)
        nan_pixels = torch.isnan(out).all(dim=2)
        assert torch.equal(nan_pixels, torch.isnan(out).any(dim=2))  # whole pixels, never a mix
        hole = nan_pixels.sum().item()
        assert hole > 0
        # No invented point: every valid output xyz is some input pixel's xyz.
        src = pcd[0, 0].reshape(3, -1).T
        points = out[0, 0].reshape(3, -1).T
        ok = torch.isnan(points).all(dim=1) | (points[:, None, :] == src[None]).all(dim=-1).any(dim=1)
        assert bool(ok.all())


def test_random_rescale_is_reproducible_and_scales_in_range() -> None:
    rgb, pcd = _coded_images(b=4)
    a = random_rescale(rgb, pcd, generator=torch.Generator().manual_seed(0))
    b = random_rescale(rgb, pcd, generator=torch.Generator().manual_seed(0))
    c = random_rescale(rgb, pcd, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a[1], b[1], equal_nan=True, rtol=0, atol=0)
    assert not torch.equal(a[0], c[0])
    batch = RandomRescale()({"rgb": rgb, "pcd": pcd, "task": ["x"] * 4}, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(batch["pcd"], a[1], equal_nan=True, rtol=0, atol=0)
    assert batch["task"] == ["x"] * 4
    with pytest.raises(ValueError, match="scale_range"):
        RandomRescale(scale_range=(1.2, 0.8))


def test_samples_carry_the_episodes_recorded_support_height(tmp_path: Path) -> None:
    store = EpisodeStore.create(tmp_path / "store")
    store.write_episode(hand_episode())                      # no height recorded
    raised = hand_episode()
    raised.meta = {"region_floor_z": 0.055}
    store.write_episode(raised)
    ds = EpisodeDataset(store, SamplerConfig(mode="trajectory", horizon=3))
    floors = {ds.sample_location(i)[0]: ds[i]["region_floor"] for i in range(len(ds))}
    assert torch.isnan(floors[0]) and floors[0].shape == () and floors[0].dtype == torch.float32
    assert float(floors[1]) == pytest.approx(0.055)
    batch = collate_samples([ds[0], ds[len(ds) - 1]])
    assert batch["region_floor"].shape == (2,)
