"""EpisodeStore: round trips, atomic writes, corruption reports, validation."""

from __future__ import annotations

import logging
import os
import shutil
import socket
from pathlib import Path

import numpy as np
import pytest

from patchalign.data import CorruptEpisodeError, Episode, EpisodeStore, pcd_from_depth
from patchalign.data import store as store_module


def _unit_quaternions(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def make_episode(
    seed: int = 0,
    *,
    num_frames: int = 4,
    cameras: tuple[str, ...] = ("front", "wrist"),
    size: tuple[int, int] = (6, 8),
    with_pcd: bool = True,
    task: str = "stack",
) -> Episode:
    """A small random episode with every optional field filled."""
    rng = np.random.default_rng(seed)
    t, ncam, (h, w) = num_frames, len(cameras), size
    pose = np.concatenate(
        [rng.normal(size=(t, 3)), _unit_quaternions(rng, t), rng.uniform(0, 1, size=(t, 1))], axis=1
    ).astype(np.float32)
    pcd = rng.normal(size=(t, ncam, 3, h, w)).astype(np.float32)
    pcd[:, :, :, 0, 0] = np.nan  # an invalid pixel must survive the round trip
    intr = np.tile(np.array([[10.0, 0.0, w / 2], [0.0, 10.0, h / 2], [0.0, 0.0, 1.0]]), (ncam, 1, 1))
    extr = np.tile(np.eye(4), (t, ncam, 1, 1))
    for f in range(t):
        for c in range(ncam):
            extr[f, c, :3, :3] = _rotation_z(0.1 * f + c)
            extr[f, c, :3, 3] = rng.normal(size=3)
    return Episode(
        rgb=rng.integers(0, 256, size=(t, ncam, 3, h, w), dtype=np.uint8),
        pcd=pcd if with_pcd else None,
        proprio=pose,
        action=np.roll(pose, -1, axis=0),
        instruction=f"do the thing {seed}",
        task=task,
        cameras=list(cameras),
        seed=seed,
        keyframes=np.array([1, t - 1], dtype=np.int64),
        intrinsics=intr,
        extrinsics=extr,
        depth=rng.uniform(0.2, 2.0, size=(t, ncam, h, w)).astype(np.float32),
        env_action=rng.normal(size=(t, 4)).astype(np.float32),
        meta={"source": "unit-test", "nested": {"a": [1, 2]}},
    )


def assert_episodes_equal(a: Episode, b: Episode) -> None:
    for name in ("rgb", "pcd", "proprio", "action", "keyframes", "intrinsics", "extrinsics", "depth", "env_action"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.dtype == y.dtype and x.shape == y.shape, name
            np.testing.assert_array_equal(x, y, err_msg=name)
    for name in ("instruction", "task", "cameras", "seed", "meta"):
        assert getattr(a, name) == getattr(b, name), name


@pytest.fixture
def store_path(tmp_path: Path) -> Path:
    return tmp_path / "store"


def _written_store(path: Path, count: int = 3) -> tuple[EpisodeStore, list[Episode]]:
    store = EpisodeStore.create(path, metadata={"origin": "test"})
    episodes = [make_episode(i, task=("stack", "push")[i % 2]) for i in range(count)]
    for i, ep in enumerate(episodes):
        assert store.write_episode(ep) == i
    return store, episodes


# ---------------------------------------------------------------- round trip
def test_round_trip_equals_what_was_written(store_path: Path) -> None:
    _, episodes = _written_store(store_path)
    reopened = EpisodeStore.open(store_path)
    assert len(reopened) == 3 and reopened.skipped == []
    assert reopened.metadata == {"origin": "test"}
    for i, ep in enumerate(episodes):
        assert_episodes_equal(reopened[i], ep)
        meta = reopened.episode_meta(i)
        assert (meta.task, meta.instruction, meta.seed, meta.num_frames) == (ep.task, ep.instruction, ep.seed, 4)
        assert meta.cameras == ("front", "wrist") and meta.image_size == (6, 8)
        assert meta.keyframes == (1, 3) and meta.path == store_path / "episodes" / f"ep_{i:06d}"
    assert [e.seed for e in reopened] == [0, 1, 2]
    assert reopened.tasks == ["push", "stack"]


def test_store_json_has_format_version_and_creation_time(store_path: Path) -> None:
    EpisodeStore.create(store_path)
    import json

    info = json.loads((store_path / "store.json").read_text())
    assert info["format"] == "patchalign.episode_store" and info["version"] == 1
    assert "T" in info["created"] and info["metadata"] == {}


def test_lookup_by_task_and_seed(store_path: Path) -> None:
    store, _ = _written_store(store_path)
    assert store.find(task="stack") == [0, 2]
    assert store.lookup(task="push", seed=1) == 1
    assert store.lookup(task="push", seed=0) is None
    assert store.has_episode_with("stack", 2) and not store.has_episode_with("stack", 1)
    with pytest.raises(ValueError, match="unknown keys"):
        store.find(colour="red")


def test_load_frames_reads_the_requested_frames_and_cameras(store_path: Path) -> None:
    store, episodes = _written_store(store_path, count=1)
    ep = episodes[0]
    out = store.load_frames(0, [2, 0, 2], cameras=["wrist"])
    np.testing.assert_array_equal(out["rgb"], ep.rgb[[2, 0, 2]][:, [1]])
    np.testing.assert_array_equal(out["pcd"], ep.pcd[[2, 0, 2]][:, [1]])
    both = store.load_frames(0, [3], cameras=[1, 0])
    np.testing.assert_array_equal(both["rgb"], ep.rgb[[3]][:, [1, 0]])
    with pytest.raises(ValueError, match="available"):
        store.load_frames(0, [0], cameras=["top"])
    with pytest.raises(IndexError, match="out of range"):
        store.load_frames(0, [4])


def test_pcd_is_computed_from_depth_when_not_stored(store_path: Path) -> None:
    store = EpisodeStore.create(store_path)
    ep = make_episode(5, with_pcd=False)
    store.write_episode(ep)
    assert not (store_path / "episodes" / "ep_000000" / "pcd").exists()
    expected = pcd_from_depth(ep.depth, ep.intrinsics, ep.extrinsics)
    loaded = EpisodeStore.open(store_path)[0]
    np.testing.assert_allclose(loaded.pcd, expected, rtol=0, atol=1e-6)
    frames = store.load_frames(0, [3, 1], cameras=["wrist"])
    np.testing.assert_allclose(frames["pcd"], expected[[3, 1]][:, [1]], rtol=0, atol=1e-6)


# ----------------------------------------------------------------- atomicity
def test_leftover_temp_folder_is_ignored_and_cleaned(store_path: Path) -> None:
    store, _ = _written_store(store_path, count=1)
    crashed = store_path / "episodes" / ".tmp-crashed-writer"
    (crashed / "rgb").mkdir(parents=True)
    (crashed / "zarr.json").write_text("{ half written")
    # A writer that is still running on this host keeps its folder.
    live = store_path / "episodes" / f".tmp-{socket.gethostname()}-{os.getppid()}-0123abcd"
    live.mkdir()
    reopened = EpisodeStore.open(store_path)
    assert len(reopened) == 1 and reopened.skipped == []
    assert reopened.write_episode(make_episode(7)) == 1
    assert not crashed.exists() and live.exists()
    assert sorted(p.name for p in (store_path / "episodes").iterdir() if not p.name.startswith(".")) == [
        "ep_000000",
        "ep_000001",
    ]


def test_failed_write_leaves_nothing_behind(store_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    store = EpisodeStore.create(store_path)
    original = store_module._write_episode_group

    def crash_midway(folder: Path, ep: Episode) -> dict:
        original(folder, ep)
        raise OSError("disk full")

    monkeypatch.setattr(store_module, "_write_episode_group", crash_midway)
    with pytest.raises(OSError, match="disk full"):
        store.write_episode(make_episode(0))
    assert list((store_path / "episodes").iterdir()) == []
    assert len(store) == 0 and len(EpisodeStore.open(store_path)) == 0


# ---------------------------------------------------------------- corruption
def test_deleted_array_is_reported_with_path(store_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    _written_store(store_path)
    broken = store_path / "episodes" / "ep_000001"
    shutil.rmtree(broken / "action")
    with pytest.raises(CorruptEpisodeError, match=r"ep_000001.*array 'action'"):
        EpisodeStore.open(store_path)
    with caplog.at_level(logging.WARNING, logger="patchalign.data.store"):
        skipping = EpisodeStore.open(store_path, on_corrupt="skip")
    assert len(skipping) == 2 and [s.path for s in skipping.skipped] == [broken]
    assert "action" in skipping.skipped[0].reason and "ep_000001" in caplog.text
    # Indices stay contiguous over the remaining episodes, and a new episode
    # does not reuse the damaged one's name.
    assert [skipping.episode_meta(i).name for i in range(2)] == ["ep_000000", "ep_000002"]
    assert skipping[1].seed == 2
    assert skipping.write_episode(make_episode(9)) == 2
    assert skipping.episode_meta(2).name == "ep_000003"


def test_truncated_attributes_are_reported(store_path: Path) -> None:
    _written_store(store_path)
    group_json = store_path / "episodes" / "ep_000002" / "zarr.json"
    group_json.write_text(group_json.read_text()[:40])
    with pytest.raises(CorruptEpisodeError, match=r"ep_000002.*unreadable"):
        EpisodeStore.open(store_path)
    skipping = EpisodeStore.open(store_path, on_corrupt="skip")
    assert len(skipping) == 2 and skipping.skipped[0].path.name == "ep_000002"


def test_attribute_and_header_mismatches_are_reported(store_path: Path) -> None:
    import json

    _written_store(store_path, count=1)
    folder = store_path / "episodes" / "ep_000000"
    group = json.loads((folder / "zarr.json").read_text())
    group["attributes"]["num_frames"] = 5  # arrays still hold 4 frames
    (folder / "zarr.json").write_text(json.dumps(group))
    with pytest.raises(CorruptEpisodeError, match=r"ep_000000.*should have shape"):
        EpisodeStore.open(store_path)
    del group["attributes"]["task"]
    (folder / "zarr.json").write_text(json.dumps(group))
    with pytest.raises(CorruptEpisodeError, match="attribute 'task' is missing"):
        EpisodeStore.open(store_path)


def test_missing_chunk_is_an_error_not_zeros(store_path: Path) -> None:
    _written_store(store_path, count=1)
    (store_path / "episodes" / "ep_000000" / "rgb" / "c.2.1.0.0.0").unlink()
    store = EpisodeStore.open(store_path)  # the cheap open check looks at the ends only
    store.load_frames(0, [1, 3])
    with pytest.raises(CorruptEpisodeError, match="missing chunk c.2.1.0.0.0"):
        store.load_frames(0, [2])
    with pytest.raises(CorruptEpisodeError, match="ep_000000"):
        store[0]


def test_damaged_chunk_is_reported(store_path: Path) -> None:
    _written_store(store_path, count=1)
    chunk = store_path / "episodes" / "ep_000000" / "pcd" / "c.1.0.0.0.0"
    chunk.write_bytes(chunk.read_bytes()[:16])
    store = EpisodeStore.open(store_path)
    with pytest.raises(CorruptEpisodeError, match=r"ep_000000: chunk pcd/c.1.0.0.0.0 does not decompress"):
        store.load_frames(0, [1])


def test_missing_store_is_a_clear_file_not_found(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        EpisodeStore.open(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="store.json is missing"):
        EpisodeStore.open(tmp_path / "empty")


def test_create_refuses_to_clobber(store_path: Path) -> None:
    _written_store(store_path, count=1)
    with pytest.raises(FileExistsError, match="exist_ok"):
        EpisodeStore.create(store_path)
    again = EpisodeStore.create(store_path, exist_ok=True, metadata={"more": 1})
    assert len(again) == 1 and EpisodeStore.open(store_path).metadata == {"origin": "test", "more": 1}
    other = store_path.parent / "not_a_store"
    other.mkdir()
    (other / "data.txt").write_text("x")
    with pytest.raises(FileExistsError, match="not empty"):
        EpisodeStore.create(other)


# ---------------------------------------------------------------- validation
def _nonunit(ep: Episode) -> None:
    ep.proprio[2, 3:7] *= 1.5


def _wrong_ncam(ep: Episode) -> None:
    ep.cameras = ["front"]


def _float_rgb(ep: Episode) -> None:
    ep.rgb = ep.rgb.astype(np.float32)


def _float64_pcd(ep: Episode) -> None:
    ep.pcd = ep.pcd.astype(np.float64)


def _open_out_of_range(ep: Episode) -> None:
    ep.action[0, 7] = 1.5


def _unsorted_keyframes(ep: Episode) -> None:
    ep.keyframes = np.array([3, 1], dtype=np.int64)


def _keyframe_out_of_range(ep: Episode) -> None:
    ep.keyframes = np.array([1, 4], dtype=np.int64)


def _short_action(ep: Episode) -> None:
    ep.action = ep.action[:3]


def _bad_extrinsics(ep: Episode) -> None:
    ep.extrinsics = ep.extrinsics[:, :1]


def _no_geometry(ep: Episode) -> None:
    ep.pcd, ep.depth = None, None


def _meta_not_json(ep: Episode) -> None:
    ep.meta = {"array": np.zeros(2)}


def _nan_proprio(ep: Episode) -> None:
    ep.proprio[1, 0] = np.nan


@pytest.mark.parametrize(
    "mutate, field",
    [
        (_nonunit, r"proprio\[:, 3:7\].*unit quaternion"),
        (_wrong_ncam, r"cameras: expected 2 names"),
        (_float_rgb, r"rgb: expected dtype uint8"),
        (_float64_pcd, r"pcd: expected dtype float32"),
        (_open_out_of_range, r"action\[:, 7\].*\[0, 1\]"),
        (_unsorted_keyframes, r"keyframes: expected strictly increasing"),
        (_keyframe_out_of_range, r"keyframes: expected frame indices in \[0, 4\)"),
        (_short_action, r"action: expected shape \(T=4, 8\)"),
        (_bad_extrinsics, r"extrinsics: expected shape"),
        (_no_geometry, r"pcd: is None"),
        (_meta_not_json, r"meta: must be JSON"),
        (_nan_proprio, r"proprio: non-finite value at frame 1"),
    ],
)
def test_invalid_episode_is_rejected_naming_the_field(store_path: Path, mutate, field: str) -> None:
    store = EpisodeStore.create(store_path)
    ep = make_episode(0)
    mutate(ep)
    with pytest.raises(ValueError, match=field):
        store.write_episode(ep)
    assert list((store_path / "episodes").iterdir()) == []


def test_valid_episode_passes_validation() -> None:
    ep = make_episode(0)
    assert ep.validate() is ep
    assert ep.num_frames == 4 and ep.num_cameras == 2 and ep.image_size == (6, 8)
