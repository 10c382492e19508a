"""RLBench readers: 3DDA's packaged .dat, raw RLBench demos, the keyframe rule.

Every test writes small files in the exact layouts (formats.md) and checks
the converted episodes against what was written.
"""

from __future__ import annotations

import json
import pickle
import sys
import types
from pathlib import Path

import blosc
import numpy as np
import pytest
import torch
from PIL import Image

from patchalign.data import EpisodeStore
from patchalign.envs.conversion import UnsafePickleError, restricted_loads
from patchalign.envs.keyframes import discover_keyframes, keyframe_observation_frames
from patchalign.envs.rlbench.format import PACKAGED_CAMERAS, RLBENCH_DEPTH_SCALE, poses_to_xyzw, rgb_from_signed
from patchalign.envs.rlbench.instructions import load_instructions
from patchalign.envs.rlbench.packaged import convert_rlbench_packaged, read_packaged_demo
from patchalign.envs.rlbench.raw import convert_rlbench_raw, decode_rlbench_depth, read_low_dim_obs, rlbench_camera_to_opencv


# ----------------------------------------------------------------- helpers
def random_unit_quaternions(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def random_poses(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 8) xyz, xyzw quaternion, openness in {0, 1}."""
    return np.concatenate(
        [rng.uniform(-0.5, 0.5, (n, 3)), random_unit_quaternions(rng, n), rng.integers(0, 2, (n, 1))], axis=1
    ).astype(np.float32)


def make_packaged_demo(rng: np.random.Generator, k: int = 2, h: int = 32, w: int = 24) -> dict:
    """The content of one .dat (as 3DDA writes it) plus the ground truth."""
    ncam = len(PACKAGED_CAMERAS)
    rgb_u8 = rng.integers(0, 256, (k, ncam, 3, h, w), dtype=np.uint8)
    # Each camera's xyz carries its camera index in x, so a wrong slice is visible.
    xyz = rng.uniform(-1, 1, (k, ncam, 3, h, w)).astype(np.float32)
    xyz[:, :, 0] = np.arange(ncam, dtype=np.float32)[None, :, None, None] * 10 + xyz[:, :, 0]
    obs = np.stack([rgb_u8.astype(np.float32) / 255.0 * 2.0 - 1.0, xyz], axis=2)  # (K, ncam, 2, 3, H, W)
    actions = random_poses(rng, k)
    gripper = random_poses(rng, k)
    content = [
        list(range(k)),
        obs,
        [torch.from_numpy(a[None]) for a in actions],
        [{cam: (0, 0) for cam in PACKAGED_CAMERAS} for _ in range(k + 1)],
        [torch.from_numpy(g[None]) for g in gripper],
        [torch.from_numpy(random_poses(rng, 5)) for _ in range(k)],
    ]
    return {"content": content, "rgb_u8": rgb_u8, "xyz": xyz, "actions": actions, "gripper": gripper}


def write_dat(path: Path, content: list) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(blosc.compress(pickle.dumps(content)))
    return path


@pytest.fixture
def packaged_root(tmp_path: Path) -> tuple[Path, dict]:
    rng = np.random.default_rng(0)
    truth = {}
    for task, variation, number in (("close_jar", 0, 0), ("close_jar", 0, 3), ("open_drawer", 2, 1)):
        demo = make_packaged_demo(rng)
        write_dat(tmp_path / "packaged" / "train" / f"{task}+{variation}" / f"ep{number}.dat", demo["content"])
        truth[(task, variation, number)] = demo
    return tmp_path / "packaged", truth


def episodes_by_key(store: EpisodeStore) -> dict:
    out = {}
    for i in range(len(store)):
        ep = store[i]
        out[(ep.task, ep.meta["variation"], ep.seed)] = ep
    return out


# ---------------------------------------------------------- packaged demos
def test_packaged_conversion_keeps_actions_poses_and_points(packaged_root, tmp_path):
    root, truth = packaged_root
    instructions = tmp_path / "instr.json"
    instructions.write_text(json.dumps({"close_jar": {"0": ["close the red jar", "screw the lid on"]}, "open_drawer+2": "open the bottom drawer"}))
    summary = convert_rlbench_packaged(root, tmp_path / "store", instructions=instructions)
    assert summary.episodes == 3 and summary.per_task == {"close_jar": 2, "open_drawer": 1}
    store = EpisodeStore.open(tmp_path / "store")
    found = episodes_by_key(store)
    assert set(found) == set(truth)
    front = PACKAGED_CAMERAS.index("front")
    for key, demo in truth.items():
        ep = found[key]
        assert ep.cameras == ["front"]
        assert ep.rgb.shape == (2, 1, 3, 32, 24) and ep.rgb.dtype == np.uint8
        np.testing.assert_array_equal(ep.rgb[:, 0], demo["rgb_u8"][:, front])
        np.testing.assert_array_equal(ep.pcd[:, 0], demo["xyz"][:, front])
        np.testing.assert_allclose(ep.action, demo["actions"], atol=1e-7)  # xyzw as stored
        np.testing.assert_allclose(ep.proprio, demo["gripper"], atol=1e-7)
        np.testing.assert_array_equal(ep.keyframes, [0, 1])
        assert ep.meta["keyframe_only"] is True
    assert found[("close_jar", 0, 3)].instruction == "close the red jar"
    assert found[("close_jar", 0, 3)].meta["instructions"] == ["close the red jar", "screw the lid on"]
    assert found[("open_drawer", 2, 1)].instruction == "open the bottom drawer"


def test_rgb_from_signed_is_exact_for_every_uint8_value():
    values = np.arange(256, dtype=np.uint8)
    signed = (values.astype(np.float32) / 255.0 * 2.0 - 1.0).astype(np.float32)
    np.testing.assert_array_equal(rgb_from_signed(signed), values)
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        rgb_from_signed(np.array([0.0, 254.0]))  # [0, 255] data mistaken for 3DDA's scale


def test_camera_selection_takes_the_named_slices(packaged_root, tmp_path):
    root, truth = packaged_root
    convert_rlbench_packaged(root, tmp_path / "store", cameras=("wrist", "left_shoulder"), tasks=["open_drawer"])
    ep = EpisodeStore.open(tmp_path / "store")[0]
    demo = truth[("open_drawer", 2, 1)]
    assert ep.cameras == ["wrist", "left_shoulder"]
    for c, name in enumerate(ep.cameras):
        np.testing.assert_array_equal(ep.pcd[:, c], demo["xyz"][:, PACKAGED_CAMERAS.index(name)])
        np.testing.assert_array_equal(ep.rgb[:, c], demo["rgb_u8"][:, PACKAGED_CAMERAS.index(name)])
    with pytest.raises(ValueError, match="overhead"):
        convert_rlbench_packaged(root, tmp_path / "store2", cameras=("overhead",))


def test_unknown_task_lists_the_available_ones(packaged_root, tmp_path):
    root, _ = packaged_root
    with pytest.raises(ValueError, match="close_jar"):
        convert_rlbench_packaged(root, tmp_path / "store", tasks=["stack_cups"])


def test_wxyz_data_are_converted_to_xyzw(tmp_path):
    rng = np.random.default_rng(1)
    demo = make_packaged_demo(rng)
    wxyz = [torch.from_numpy(a[None][:, [0, 1, 2, 6, 3, 4, 5, 7]]) for a in demo["actions"]]
    demo["content"][2] = wxyz
    demo["content"][4] = [torch.from_numpy(g[None][:, [0, 1, 2, 6, 3, 4, 5, 7]]) for g in demo["gripper"]]
    write_dat(tmp_path / "src" / "train" / "turn_tap+1" / "ep0.dat", demo["content"])
    convert_rlbench_packaged(tmp_path / "src", tmp_path / "store", quaternion_order="wxyz")
    ep = EpisodeStore.open(tmp_path / "store")[0]
    np.testing.assert_allclose(ep.action, demo["actions"], atol=1e-7)
    np.testing.assert_allclose(ep.proprio, demo["gripper"], atol=1e-7)


def test_non_unit_quaternion_and_ambiguous_order_are_refused(tmp_path):
    rng = np.random.default_rng(2)
    poses = random_poses(rng, 3)
    poses[1, 3:7] *= 1.2
    with pytest.raises(ValueError, match="unit quaternion"):
        poses_to_xyzw(poses, order="xyzw", name="demo")
    with pytest.raises(ValueError, match="ambiguous or unknown"):
        poses_to_xyzw(random_poses(rng, 2), order="auto", name="demo")
    demo = make_packaged_demo(rng)
    demo["content"][2][0] = demo["content"][2][0] * 2.0  # a non-unit quaternion in the file
    write_dat(tmp_path / "src" / "train" / "turn_tap+0" / "ep0.dat", demo["content"])
    with pytest.raises(ValueError, match=r"ep0\.dat.*unit quaternion"):
        convert_rlbench_packaged(tmp_path / "src", tmp_path / "store")


def test_truncated_and_misshapen_files_name_the_file_and_the_expectation(tmp_path):
    rng = np.random.default_rng(3)
    good = make_packaged_demo(rng)["content"]
    path = write_dat(tmp_path / "ep0.dat", good)
    truncated = tmp_path / "ep1.dat"
    truncated.write_bytes(path.read_bytes()[:200])
    with pytest.raises(ValueError, match=r"ep1\.dat.*truncated"):
        read_packaged_demo(truncated)
    with pytest.raises(ValueError, match=r"ep2\.dat: expected a 6-element list.*got 5 elements"):
        read_packaged_demo(write_dat(tmp_path / "ep2.dat", good[:5]))
    bad_obs = list(good)
    bad_obs[1] = good[1][:, :, 0]  # RGB only: 5-D
    with pytest.raises(ValueError, match=r"ep3\.dat: element 1.*\(K, ncam, 2, 3, H, W\)"):
        read_packaged_demo(write_dat(tmp_path / "ep3.dat", bad_obs))
    short_actions = list(good)
    short_actions[2] = good[2][:1]
    with pytest.raises(ValueError, match=r"ep4\.dat: element 2.*K=2"):
        read_packaged_demo(write_dat(tmp_path / "ep4.dat", short_actions))
    wrong_width = list(good)
    wrong_width[4] = [torch.zeros(1, 7) for _ in range(2)]
    with pytest.raises(ValueError, match=r"ep5\.dat: element 4.*\(1, 8\)"):
        read_packaged_demo(write_dat(tmp_path / "ep5.dat", wrong_width))
    cams = list(good)
    cams[3] = [{"front": (0, 0)} for _ in range(3)]
    with pytest.raises(ValueError, match=r"ep6\.dat: element 3.*ncam=4"):
        read_packaged_demo(write_dat(tmp_path / "ep6.dat", cams))


class _Exploit:
    def __reduce__(self):
        return (print, ("pwned",))


def test_restricted_unpickler_refuses_foreign_globals(tmp_path):
    payload = pickle.dumps([1, _Exploit()])
    with pytest.raises(UnsafePickleError, match="builtins.print"):
        restricted_loads(payload, source="x.pkl")
    # Tensors and arrays, the data the readers need, still load.
    data = restricted_loads(pickle.dumps({"t": torch.arange(4.0), "a": np.ones(2), "r": range(3)}), source="ok.pkl")
    assert torch.equal(data["t"], torch.arange(4.0)) and data["a"].sum() == 2 and list(data["r"]) == [0, 1, 2]


def test_clip_feature_instructions_go_to_a_sidecar(packaged_root, tmp_path, caplog):
    root, _ = packaged_root
    features = torch.randn(2, 53, 512)
    pkl = tmp_path / "instructions.pkl"
    pkl.write_bytes(pickle.dumps({"close_jar": {0: features}}))
    with caplog.at_level("WARNING"):
        summary = convert_rlbench_packaged(root, tmp_path / "store", instructions=pkl, tasks=["close_jar"])
    store = EpisodeStore.open(tmp_path / "store")
    ep = store[0]
    assert ep.instruction == "close jar, variation 0"
    assert ep.meta["instruction_source"] == "features"
    sidecar = store.path / ep.meta["instruction_features"]
    np.testing.assert_array_equal(np.load(sidecar), features.numpy())
    assert any("no instruction text for close_jar+0" in w for w in summary.warnings)
    assert "no instruction text" in caplog.text


def test_cli_convert_rlbench_packaged(packaged_root, tmp_path, capsys):
    from patchalign.cli import main

    root, _ = packaged_root
    txt = tmp_path / "instr.txt"
    txt.write_text("# task+variation<TAB>text\nclose_jar+0\tclose the jar\nopen_drawer+2\topen the drawer\n")
    rc = main(["convert", "rlbench-packaged", str(root), "--out", str(tmp_path / "store"), "--cameras", "front", "--instructions", str(txt), "--tasks", "open_drawer"])
    assert rc == 0
    store = EpisodeStore.open(tmp_path / "store")
    assert len(store) == 1 and store[0].instruction == "open the drawer"
    assert "wrote 1 episodes" in capsys.readouterr().out


# --------------------------------------------------------------- keyframes
def planted_trajectory() -> tuple[np.ndarray, np.ndarray]:
    """T = 40: rest at 8-11, gripper closes at 15, a long rest at 26-35."""
    t = 40
    gripper = np.ones(t)
    gripper[15:] = 0.0
    velocities = np.full((t, 7), 0.5)
    velocities[8:12] = 0.01
    velocities[26:36] = -0.05
    return gripper, velocities


def test_keyframes_find_exactly_the_planted_events():
    gripper, velocities = planted_trajectory()
    # rest at 8 (9-11 inside the cool-down), close at 15, rest at 26 and again at 31
    # (cool-down of 4 frames over, still at rest), the last frame 39.
    np.testing.assert_array_equal(discover_keyframes(gripper, velocities), [8, 15, 26, 31, 39])
    # A longer cool-down swallows the second rest of the long pause.
    np.testing.assert_array_equal(discover_keyframes(gripper, velocities, rest_cooldown=10), [8, 15, 26, 39])
    # Tighter velocity threshold: the 0.05 rad/s pause no longer counts as rest.
    np.testing.assert_array_equal(discover_keyframes(gripper, velocities, velocity_atol=0.02), [8, 15, 39])
    # Without velocities (CALVIN): gripper changes and the last frame.
    np.testing.assert_array_equal(discover_keyframes(gripper), [15, 39])


def test_keyframe_next_to_the_last_frame_is_dropped_and_rest_needs_steady_gripper():
    gripper = np.ones(20)
    gripper[18:] = 0.0  # closes at 18, the last frame is 19
    velocities = np.full((20, 7), 0.5)
    velocities[4] = 0.0  # at rest with a steady gripper: a keyframe
    velocities[17] = 0.0  # at rest, but frame 18 differs: not steady, no rest keyframe
    # 18 (gripper change) is dropped: it is the last frame's immediate neighbour.
    np.testing.assert_array_equal(discover_keyframes(gripper, velocities), [4, 19])
    np.testing.assert_array_equal(keyframe_observation_frames(np.array([4, 19])), [0, 4])


# ------------------------------------------------------------ raw RLBench
def rlbench_encode_depth(normalised: np.ndarray) -> np.ndarray:
    """RLBench's encoder, written from its description: 24-bit fixed point, R = high byte."""
    value = np.clip(np.floor(normalised * RLBENCH_DEPTH_SCALE + 0.5), 0, RLBENCH_DEPTH_SCALE).astype(np.uint32)
    return np.stack([(value >> 16) & 255, (value >> 8) & 255, value & 255], axis=-1).astype(np.uint8)


def test_depth_png_decoding_matches_the_rlbench_encoding(tmp_path):
    near, far = 0.01, 4.5
    # One hand-computed pixel: R = 0x80 is 2**23 of 2**24 - 1.
    single = np.array([[[0x80, 0, 0]]], dtype=np.uint8)
    assert decode_rlbench_depth(single, near, far)[0, 0] == pytest.approx(near + 2**23 / (2**24 - 1) * (far - near), abs=1e-12)
    rng = np.random.default_rng(4)
    metric = rng.uniform(0.5, 3.0, (24, 32))
    png = tmp_path / "0.png"
    Image.fromarray(rlbench_encode_depth((metric - near) / (far - near))).save(png)
    decoded = decode_rlbench_depth(np.asarray(Image.open(png)), near, far)
    assert np.abs(decoded - metric).max() <= (far - near) / RLBENCH_DEPTH_SCALE  # one quantisation step
    with pytest.raises(ValueError, match="packed in RGB"):
        decode_rlbench_depth(np.zeros((4, 4), dtype=np.uint16), near, far)


def pyrep_intrinsics(width: int, height: int, fov_deg: float) -> np.ndarray:
    """PyRep's intrinsic matrix (negative focal lengths), from its documented formula."""
    res = np.array([width, height], dtype=np.float64)
    pa = np.radians([fov_deg, fov_deg])
    ratio = width / height
    if ratio > 1:
        pa[1] = 2 * np.arctan(np.tan(pa[1] / 2) / ratio)
    elif ratio < 1:
        pa[0] = 2 * np.arctan(np.tan(pa[0] / 2) * ratio)
    focal = -res / (2 * np.tan(pa / 2))
    return np.array([[focal[0], 0, res[0] / 2], [0, focal[1], res[1] / 2], [0, 0, 1]])


def rlbench_reference_cloud(depth: np.ndarray, extrinsics: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """RLBench's back-projection, restated: world = R K^-1 [u d, v d, d] + C, u = column index."""
    h, w = depth.shape
    v, u = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    pix = np.stack([u * depth, v * depth, depth], axis=-1)  # (H, W, 3)
    cam = pix @ np.linalg.inv(intrinsics).T
    return cam @ extrinsics[:3, :3].T + extrinsics[:3, 3]  # (H, W, 3)


def random_camera_pose(rng: np.random.Generator) -> np.ndarray:
    q = random_unit_quaternions(rng, 1)[0]
    from patchalign.geometry import quaternion_to_matrix

    pose = np.eye(4)
    pose[:3, :3] = quaternion_to_matrix(torch.from_numpy(q), order="xyzw").numpy()
    pose[:3, 3] = rng.uniform(-1, 1, 3)
    return pose


def rlbench_classes() -> tuple[type, type]:
    """Fresh classes named like rlbench's Demo and Observation (the package is not installed)."""

    def init(self, observations):
        self._observations = observations
        self.random_seed = None

    demo = type("Demo", (), {"__module__": "rlbench.demo", "__qualname__": "Demo", "__init__": init})
    observation = type("Observation", (), {"__module__": "rlbench.backend.observation", "__qualname__": "Observation"})
    return demo, observation


def pickle_as_rlbench(obj, monkeypatch, classes: dict[str, type]) -> bytes:
    """Pickle ``obj`` while fake ``rlbench`` modules make its classes importable by name."""
    with monkeypatch.context() as m:
        for name in ("rlbench", "rlbench.demo", "rlbench.backend", "rlbench.backend.observation", "rlbench.backend.task"):
            m.setitem(sys.modules, name, types.ModuleType(name))
        for cls in classes.values():
            setattr(sys.modules[cls.__module__], cls.__qualname__, cls)
        return pickle.dumps(obj)


def write_raw_episode(folder: Path, rng: np.random.Generator, monkeypatch, *, t: int = 12, h: int = 24, w: int = 32) -> dict:
    """A raw RLBench episode folder with planted keyframes 4 (rest), 7 (gripper), 11 (last)."""
    gripper = np.ones(t)
    gripper[7:] = 0.0
    velocities = np.full((t, 7), 0.3)
    velocities[4] = 0.0
    poses = random_poses(rng, t).astype(np.float64)
    poses[:, 7] = gripper
    near, far = 0.1, 3.0
    intrinsics = pyrep_intrinsics(w, h, 60.0)
    demo_cls, obs_cls = rlbench_classes()
    observations, truth_rgb, truth_depth, extrinsics = [], [], [], []
    for i in range(t):
        obs = obs_cls()
        obs.gripper_pose = poses[i, :7].copy()
        obs.gripper_open = float(gripper[i])
        obs.joint_velocities = velocities[i].copy()
        pose = random_camera_pose(rng)
        obs.misc = {
            "front_camera_intrinsics": intrinsics,
            "front_camera_extrinsics": pose,
            "front_camera_near": near,
            "front_camera_far": far,
        }
        observations.append(obs)
        rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        normalised = rng.uniform(0.1, 0.9, (h, w))
        (folder / "front_rgb").mkdir(parents=True, exist_ok=True)
        (folder / "front_depth").mkdir(parents=True, exist_ok=True)
        Image.fromarray(rgb).save(folder / "front_rgb" / f"{i}.png")
        Image.fromarray(rlbench_encode_depth(normalised)).save(folder / "front_depth" / f"{i}.png")
        quantised = np.floor(normalised * RLBENCH_DEPTH_SCALE + 0.5) / RLBENCH_DEPTH_SCALE
        truth_rgb.append(rgb)
        truth_depth.append(near + quantised * (far - near))
        extrinsics.append(pose)
    payload = pickle_as_rlbench(demo_cls(observations), monkeypatch, {"demo": demo_cls, "obs": obs_cls})
    (folder / "low_dim_obs.pkl").write_bytes(payload)
    (folder / "variation_descriptions.pkl").write_bytes(pickle.dumps(["push the red button", "press red"]))
    return {"poses": poses, "rgb": truth_rgb, "depth": truth_depth, "extrinsics": extrinsics, "intrinsics": intrinsics}


def test_raw_conversion_reproduces_rlbench_point_clouds(tmp_path, monkeypatch):
    rng = np.random.default_rng(5)
    folder = tmp_path / "raw" / "push_buttons" / "variation3" / "episodes" / "episode7"
    truth = write_raw_episode(folder, rng, monkeypatch)
    assert "rlbench" not in sys.modules  # the reader must not need the package
    summary = convert_rlbench_raw(tmp_path / "raw", tmp_path / "store")
    assert summary.per_task == {"push_buttons": 1}
    ep = EpisodeStore.open(tmp_path / "store")[0]
    keyframes, obs_frames = [4, 7, 11], [0, 4, 7]
    assert ep.meta["keyframe_frames"] == keyframes and ep.meta["observation_frames"] == obs_frames
    assert (ep.task, ep.meta["variation"], ep.seed) == ("push_buttons", 3, 7)
    assert ep.instruction == "push the red button" and ep.meta["instructions"] == ["push the red button", "press red"]
    np.testing.assert_allclose(ep.action, truth["poses"][keyframes], atol=1e-6)
    np.testing.assert_allclose(ep.proprio, truth["poses"][obs_frames], atol=1e-6)
    for t, frame in enumerate(obs_frames):
        np.testing.assert_array_equal(ep.rgb[t, 0], truth["rgb"][frame].transpose(2, 0, 1))
        np.testing.assert_allclose(ep.depth[t, 0], truth["depth"][frame], atol=1e-6)
        reference = rlbench_reference_cloud(truth["depth"][frame], truth["extrinsics"][frame], truth["intrinsics"])
        np.testing.assert_allclose(ep.pcd[t, 0], reference.transpose(2, 0, 1), atol=1e-5)
    # The stored camera is in the OpenCV convention: positive focal lengths, rigid camera-to-world.
    assert (ep.intrinsics[0, 0, 0] > 0) and (ep.intrinsics[0, 1, 1] > 0)


def test_raw_conversion_resizes_with_consistent_intrinsics(tmp_path, monkeypatch):
    rng = np.random.default_rng(6)
    folder = tmp_path / "raw" / "close_jar" / "variation0" / "episodes" / "episode0"
    truth = write_raw_episode(folder, rng, monkeypatch)
    # A constant depth plane: the resized cloud must be the exact back-projection
    # at the input coordinate each output pixel samples, (j + 0.5) * 2 - 0.5.
    for i in range(12):
        Image.fromarray(rlbench_encode_depth(np.full((24, 32), 0.5))).save(folder / "front_depth" / f"{i}.png")
    convert_rlbench_raw(tmp_path / "raw", tmp_path / "store", image_size=(12, 16))
    ep = EpisodeStore.open(tmp_path / "store")[0]
    assert ep.rgb.shape == (3, 1, 3, 12, 16)
    d = 0.1 + np.floor(0.5 * RLBENCH_DEPTH_SCALE + 0.5) / RLBENCH_DEPTH_SCALE * 2.9
    k_rl = truth["intrinsics"]
    v, u = np.meshgrid(np.arange(12) * 2 + 0.5, np.arange(16) * 2 + 0.5, indexing="ij")
    pix = np.stack([u * d, v * d, np.full_like(u, d)], axis=-1) @ np.linalg.inv(k_rl).T
    pose = truth["extrinsics"][0]
    np.testing.assert_allclose(ep.pcd[0, 0], (pix @ pose[:3, :3].T + pose[:3, 3]).transpose(2, 0, 1), atol=1e-5)


def test_raw_pickle_with_other_rlbench_classes_is_refused(tmp_path, monkeypatch):
    task_cls = type("Task", (), {"__module__": "rlbench.backend.task", "__qualname__": "Task"})
    path = tmp_path / "low_dim_obs.pkl"
    path.write_bytes(pickle_as_rlbench(task_cls(), monkeypatch, {"task": task_cls}))
    with pytest.raises(UnsafePickleError, match=r"rlbench\.backend\.task\.Task"):
        read_low_dim_obs(path)


def test_pyrep_camera_to_opencv_keeps_the_points():
    rng = np.random.default_rng(7)
    k_rl = pyrep_intrinsics(32, 24, 50.0)
    pose = random_camera_pose(rng)
    k_cv, e_cv = rlbench_camera_to_opencv(k_rl, pose)
    assert k_cv[0, 0] > 0 and k_cv[1, 1] > 0
    np.testing.assert_allclose(e_cv[:3, :3] @ e_cv[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(e_cv[:3, :3]) == pytest.approx(1.0)
    depth = rng.uniform(0.5, 2.0, (24, 32))
    from patchalign.data import pcd_from_depth

    ours = pcd_from_depth(depth[None, None], k_cv[None], e_cv[None, None])[0, 0]
    np.testing.assert_allclose(ours, rlbench_reference_cloud(depth, pose, k_rl).transpose(2, 0, 1), atol=1e-5)


def test_instructions_from_a_raw_rlbench_tree(tmp_path):
    for task, var, texts in (("close_jar", 0, ["close the jar"]), ("close_jar", 4, ["close the lime jar", "twist shut"])):
        folder = tmp_path / "raw" / task / f"variation{var}"
        folder.mkdir(parents=True)
        (folder / "variation_descriptions.pkl").write_bytes(pickle.dumps(texts))
    table = load_instructions(tmp_path / "raw")
    assert table.texts == {("close_jar", 0): ["close the jar"], ("close_jar", 4): ["close the lime jar", "twist shut"]}
    bad = tmp_path / "bad.txt"
    bad.write_text("close_jar 0 close it\n")
    with pytest.raises(ValueError, match=r"bad\.txt:1"):
        load_instructions(bad)
