"""RLBench demonstrations -> keyframe-only episodes (method spec §5 and §7).

Two sources are read (layouts in ``shared/spec/formats.md``):

1. **3D Diffuser Actor's packaged demos** ("Peract_packaged"):
   ``ROOT/{train,val}/{task}+{variation}/ep{N}.dat``, each a blosc-compressed
   pickle of a 6-element list for one demo of K keyframes::

       0  frame ids, range(K)
       1  (K, ncam, 2, 3, H, W): per camera [0] RGB in [-1, 1], [1] world XYZ
       2  K x (1, 8): the next keyframe's action
       3  K+1 dicts {camera: (u, v)} (only the key order = camera order is used)
       4  K x (1, 8): the current gripper state
       5  K x (N_i, 8): dense poses from this keyframe to the next

   3DDA writes element 1 with ``torch.Tensor.numpy()``; either a numpy array
   or a tensor is accepted everywhere.

2. **Raw RLBench demos** (``episodeN/low_dim_obs.pkl``, ``{cam}_rgb/{i}.png``,
   ``{cam}_depth/{i}.png``, ``variation_descriptions.pkl``), cut into
   keyframes with :func:`~patchalign.benchmarks.keyframes.discover_keyframes`.

Both produce the same :class:`~patchalign.data.Episode`: T = K frames, frame
t observes the scene at the t-th observation frame (frame 0, then every
keyframe but the last), ``proprio[t]`` is the gripper state there and
``action[t]`` the pose at the next keyframe; every frame is a keyframe.

Facts of RLBench this module relies on (checked against RLBench / PyRep
source through the project's code search, restated in our words):

* Poses are ``x, y, z, qx, qy, qz, qw`` (PyRep's quaternion order is xyzw)
  followed by ``gripper_open`` in {0, 1}.
* Depth PNGs pack a 24-bit integer into R (high byte), G, B (low byte); the
  integer over ``2**24 - 1`` is the depth normalised between the camera's
  near and far planes, so metres = near + value * (far - near). The planes
  are stored per frame in ``obs.misc['{cam}_camera_near' / '_far']``.
* ``obs.misc['{cam}_camera_extrinsics']`` is the camera pose in the world
  (camera-to-world), and ``'{cam}_camera_intrinsics'`` is PyRep's matrix
  whose focal lengths are *negative* (-W / (2 tan(fov/2))): RLBench's camera
  frame has x and y opposite to OpenCV's. RLBench back-projects pixel
  (column u, row v) at depth d to ``R K^-1 [u d, v d, d] + C`` with pixel
  indices (no half-pixel offset). :func:`rlbench_camera_to_opencv` turns both
  matrices into the OpenCV convention of ``docs/contracts.md`` so that our
  back-projection reproduces RLBench's point cloud.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from patchalign.benchmarks.conversion import ConversionSummary, open_output_store, restricted_loads, save_npy_atomic
from patchalign.benchmarks.keyframes import (
    DEFAULT_REST_COOLDOWN,
    DEFAULT_VELOCITY_ATOL,
    discover_keyframes,
    keyframe_observation_frames,
)

if TYPE_CHECKING:
    from patchalign.data import Episode, EpisodeStore

logger = logging.getLogger(__name__)

__all__ = [
    "PACKAGED_CAMERAS",
    "RLBENCH_DEPTH_SCALE",
    "RLBENCH_QUATERNION_ORDER",
    "InstructionTable",
    "PackagedDemo",
    "RawDemo",
    "convert_rlbench_packaged",
    "convert_rlbench_raw",
    "decode_rlbench_depth",
    "load_instructions",
    "poses_to_xyzw",
    "read_low_dim_obs",
    "read_packaged_demo",
    "read_raw_demo",
    "rgb_from_signed",
    "rlbench_camera_to_opencv",
]

# Camera order of 3DDA's packaged data (its packaging script's default).
PACKAGED_CAMERAS: tuple[str, ...] = ("left_shoulder", "right_shoulder", "wrist", "front")
# RLBench (PyRep) stores quaternions as x, y, z, w.
RLBENCH_QUATERNION_ORDER = "xyzw"
# RLBench's fixed-point scale of depth PNGs: 24 bits.
RLBENCH_DEPTH_SCALE = 2**24 - 1
_QUATERNION_ORDERS = ("xyzw", "wxyz")
_PACKAGED_ELEMENTS = "[frame_ids, obs (K,ncam,2,3,H,W), actions K x (1,8), camera dicts, gripper K x (1,8), trajectories]"
# Where converters put side arrays the episode meta points to (relative to the store root).
INSTRUCTION_FEATURES_DIR = Path("meta") / "instruction_features"


# ===================================================================== poses
def poses_to_xyzw(poses: np.ndarray, *, order: str, name: str) -> np.ndarray:
    """Validate 8-vector poses and return them with an xyzw quaternion.

    Args:
        poses: ``(N, 8)`` x, y, z (m), a quaternion in ``order``, openness.
        order: the quaternion order of ``poses``: ``"xyzw"`` (RLBench's) or
            ``"wxyz"``; anything else is refused rather than guessed.
        name: what the poses are (a file and field), for error messages.

    Returns:
        ``(N, 8)`` float32 x, y, z, qx, qy, qz, qw, openness.

    Raises:
        ValueError: unknown order, wrong shape, non-finite values or a
            quaternion whose norm is not 1 (within 1e-3).
    """
    if order not in _QUATERNION_ORDERS:
        raise ValueError(
            f"{name}: quaternion order {order!r} is ambiguous or unknown; pass order='xyzw' (RLBench's) or 'wxyz' explicitly"
        )
    import torch

    from patchalign.geometry import check_unit_quaternion, reorder_quaternion

    arr = np.asarray(poses, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 8:
        raise ValueError(f"{name}: expected poses of shape (N, 8) [xyz, quaternion, openness], got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: poses contain NaN or inf")
    quat = torch.from_numpy(arr[:, 3:7])
    try:
        check_unit_quaternion(quat, atol=1e-3, name=f"{name} quaternion ({order})")
    except ValueError as err:
        raise ValueError(f"{err}; the data are not poses of this layout or the quaternion order is wrong") from None
    quat = reorder_quaternion(quat, src=order, dst="xyzw").numpy()
    out = np.concatenate([arr[:, :3], quat, arr[:, 7:8]], axis=1)
    return out.astype(np.float32)


def rgb_from_signed(rgb: np.ndarray) -> np.ndarray:
    """RGB scaled to [-1, 1] (3DDA's storage) -> uint8, exactly.

    ``round((x + 1) / 2 * 255)``; values outside [-1, 1] by more than 1e-3
    are refused (they would mean the data are not in this scale).
    """
    arr = np.asarray(rgb, dtype=np.float64)
    if not np.isfinite(arr).all():
        raise ValueError("rgb: contains NaN or inf")
    lo, hi = float(arr.min()), float(arr.max())
    if lo < -1.001 or hi > 1.001:
        raise ValueError(f"rgb: expected values in [-1, 1] (3DDA's scaling), got range [{lo:.3f}, {hi:.3f}]")
    return np.clip(np.rint((arr + 1.0) / 2.0 * 255.0), 0, 255).astype(np.uint8)


# ============================================================ packaged demos
@dataclass(frozen=True)
class PackagedDemo:
    """One demo of 3DDA's packaged RLBench data, validated.

    Attributes:
        path: the ``.dat`` file.
        frame_ids: ``(K,)`` int64.
        rgb: ``(K, ncam, 3, H, W)`` float32 in [-1, 1].
        xyz: ``(K, ncam, 3, H, W)`` float32 world XYZ (m).
        action: ``(K, 8)`` float32 next keyframe pose (quaternion as stored).
        gripper: ``(K, 8)`` float32 current gripper state (as stored).
        trajectories: K arrays ``(N_i, 8)``, or empty when not stored.
        cameras: ``ncam`` camera names in the order of the camera axis.
    """

    path: Path
    frame_ids: np.ndarray
    rgb: np.ndarray
    xyz: np.ndarray
    action: np.ndarray
    gripper: np.ndarray
    trajectories: list[np.ndarray]
    cameras: tuple[str, ...]

    @property
    def num_keyframes(self) -> int:
        """K."""
        return int(self.rgb.shape[0])

    def camera_index(self, names: Sequence[str]) -> list[int]:
        """Positions of ``names`` on the camera axis; unknown names raise."""
        missing = [c for c in names if c not in self.cameras]
        if missing:
            raise ValueError(f"{self.path}: cameras {missing} are not stored; this demo has {list(self.cameras)}")
        return [self.cameras.index(c) for c in names]


def read_packaged_demo(path: str | os.PathLike) -> PackagedDemo:
    """Read and validate one 3DDA ``.dat`` demo.

    Raises:
        FileNotFoundError: no such file.
        ValueError: the file is truncated, not blosc/pickle, or its layout is
            not the 6-element list (the message names the file, the element
            and what was expected).
    """
    path = Path(path)
    raw = path.read_bytes()
    try:
        import blosc

        data = blosc.decompress(raw)
    except Exception as err:  # blosc raises its own error types
        raise ValueError(
            f"{path}: not a blosc-compressed packaged demo ({type(err).__name__}: {err}); the file may be truncated "
            f"({len(raw)} bytes)"
        ) from err
    content = restricted_loads(data, source=str(path))
    return _validate_packaged(content, path)


def _to_numpy(value: Any) -> np.ndarray:
    if hasattr(value, "detach"):  # a torch tensor
        return value.detach().cpu().numpy()
    return np.asarray(value)


def _validate_packaged(content: Any, path: Path) -> PackagedDemo:
    if not isinstance(content, (list, tuple)) or len(content) != 6:
        got = f"{len(content)} elements" if isinstance(content, (list, tuple)) else type(content).__name__
        raise ValueError(f"{path}: expected a 6-element list {_PACKAGED_ELEMENTS}, got {got}")
    frame_ids_raw, obs_raw, actions_raw, cams_raw, gripper_raw, traj_raw = content
    obs = _to_numpy(obs_raw)
    if obs.ndim != 6 or obs.shape[2] != 2 or obs.shape[3] != 3:
        raise ValueError(f"{path}: element 1 (observations): expected shape (K, ncam, 2, 3, H, W), got {obs.shape}")
    k, ncam = obs.shape[:2]
    if k < 1:
        raise ValueError(f"{path}: element 1 (observations): the demo has no keyframes")
    frame_ids = np.asarray(list(frame_ids_raw), dtype=np.int64)
    if frame_ids.shape != (k,):
        raise ValueError(f"{path}: element 0 (frame ids): expected {k} ids (K of element 1), got {frame_ids.shape[0]}")
    action = _stack_poses(actions_raw, k, path, "element 2 (next keyframe actions)")
    gripper = _stack_poses(gripper_raw, k, path, "element 4 (gripper states)")
    cameras = _camera_names(cams_raw, k, ncam, path)
    trajectories = _trajectories(traj_raw, k, path)
    obs = obs.astype(np.float32, copy=False)
    return PackagedDemo(
        path=path,
        frame_ids=frame_ids,
        rgb=obs[:, :, 0],
        xyz=obs[:, :, 1],
        action=action,
        gripper=gripper,
        trajectories=trajectories,
        cameras=cameras,
    )


def _stack_poses(items: Any, k: int, path: Path, what: str) -> np.ndarray:
    if not isinstance(items, (list, tuple)) or len(items) != k:
        got = len(items) if isinstance(items, (list, tuple)) else type(items).__name__
        raise ValueError(f"{path}: {what}: expected a list of K={k} poses of shape (1, 8), got {got}")
    rows = []
    for i, item in enumerate(items):
        arr = _to_numpy(item)
        if arr.size != 8:
            raise ValueError(f"{path}: {what}: item {i} should have shape (1, 8), got {arr.shape}")
        rows.append(arr.reshape(8))
    return np.stack(rows).astype(np.float32)


def _camera_names(dicts: Any, k: int, ncam: int, path: Path) -> tuple[str, ...]:
    if not isinstance(dicts, (list, tuple)) or len(dicts) not in (k, k + 1) or not all(isinstance(d, dict) for d in dicts):
        got = len(dicts) if isinstance(dicts, (list, tuple)) else type(dicts).__name__
        raise ValueError(f"{path}: element 3 (camera dicts): expected K+1={k + 1} dicts {{camera: (u, v)}}, got {got}")
    names = tuple(str(c) for c in dicts[0])
    if len(names) != ncam:
        raise ValueError(
            f"{path}: element 3 (camera dicts) names {len(names)} cameras {list(names)}, but element 1 has ncam={ncam}"
        )
    return names


def _trajectories(items: Any, k: int, path: Path) -> list[np.ndarray]:
    if not isinstance(items, (list, tuple)) or len(items) not in (0, k):
        got = len(items) if isinstance(items, (list, tuple)) else type(items).__name__
        raise ValueError(f"{path}: element 5 (trajectories): expected K={k} arrays (N_i, 8) or none, got {got}")
    out = []
    for i, item in enumerate(items):
        arr = _to_numpy(item).astype(np.float32)
        if arr.ndim != 2 or arr.shape[1] != 8:
            raise ValueError(f"{path}: element 5 (trajectories): item {i} should have shape (N, 8), got {arr.shape}")
        out.append(arr)
    return out


# ============================================================== instructions
@dataclass
class InstructionTable:
    """Instructions per (task, variation): texts and/or precomputed features.

    Attributes:
        texts: ``{(task, variation): [instruction, ...]}``.
        features: ``{(task, variation): (n, L, D) float32}``, e.g. 3DDA's CLIP
            token features (n paraphrases, L = 53 tokens, D = 512).
        source: where the table was read from (for logs and episode meta).
    """

    texts: dict[tuple[str, int], list[str]] = field(default_factory=dict)
    features: dict[tuple[str, int], np.ndarray] = field(default_factory=dict)
    source: str = ""

    def add_texts(self, task: str, variation: int, texts: Iterable[str], where: str) -> None:
        """Append instruction strings for (task, variation)."""
        texts = list(texts)
        if not texts or not all(isinstance(t, str) and t.strip() for t in texts):
            raise ValueError(f"{where}: instructions for {task}+{variation} must be non-empty strings, got {texts!r}")
        self.texts.setdefault((task, int(variation)), []).extend(t.strip() for t in texts)


def load_instructions(path: str | os.PathLike) -> InstructionTable:
    """Read instructions for RLBench task variations.

    Accepted sources:

    * a folder of raw RLBench demos: every ``variation_descriptions.pkl``
      below it (RLBench's ``{task}/variation{V}/`` or PerAct's
      ``{task}/all_variations/episodes/episode{N}/`` with
      ``variation_number.pkl``);
    * ``.json``: ``{task: {variation: [str, ...] | str}}`` or
      ``{"task+variation": [str, ...] | str}``;
    * ``.txt``: one ``task+variation<TAB>instruction`` per line (``#``
      comments and blank lines ignored; repeated keys add paraphrases);
    * ``.pkl``: 3DDA's ``{task: {variation: Tensor(n, 53, 512)}}`` of CLIP
      token features, or the same nesting with lists of strings.

    Raises:
        FileNotFoundError: the path does not exist.
        ValueError: the content has another structure (named in the message).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"instructions: {path} does not exist")
    table = InstructionTable(source=str(path))
    if path.is_dir():
        _instructions_from_raw_tree(path, table)
    elif path.suffix == ".json":
        _instructions_from_json(path, table)
    elif path.suffix == ".txt":
        _instructions_from_txt(path, table)
    elif path.suffix in (".pkl", ".pickle"):
        _instructions_from_pickle(path, table)
    else:
        raise ValueError(f"instructions: {path} should be a folder of raw RLBench demos, a .json, .txt or .pkl file")
    if not table.texts and not table.features:
        raise ValueError(f"instructions: no instructions found in {path}")
    return table


def _split_task_variation(key: str, where: str) -> tuple[str, int]:
    task, sep, variation = str(key).rpartition("+")
    if not sep or not task or not variation.isdigit():
        raise ValueError(f"{where}: expected a key 'task+variation' (e.g. 'close_jar+0'), got {key!r}")
    return task, int(variation)


def _as_text_list(value: Any, where: str) -> list[str]:
    if isinstance(value, str):
        return [value]
    if isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value):
        return list(value)
    raise ValueError(f"{where}: expected a string or a list of strings, got {type(value).__name__}")


def _instructions_from_json(path: Path, table: InstructionTable) -> None:
    try:
        content = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"instructions: {path} is not valid JSON ({err})") from err
    if not isinstance(content, dict):
        raise ValueError(f"instructions: {path} should hold a JSON object")
    for key, value in content.items():
        if isinstance(value, dict):
            for variation, texts in value.items():
                if not str(variation).isdigit():
                    raise ValueError(f"instructions: {path}: variation keys of {key!r} must be integers, got {variation!r}")
                table.add_texts(key, int(variation), _as_text_list(texts, f"{path}[{key}][{variation}]"), str(path))
        else:
            task, variation = _split_task_variation(key, str(path))
            table.add_texts(task, variation, _as_text_list(value, f"{path}[{key}]"), str(path))


def _instructions_from_txt(path: Path, table: InstructionTable) -> None:
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        key, sep, text = line.partition("\t")
        if not sep:
            raise ValueError(f"instructions: {path}:{number}: expected 'task+variation<TAB>instruction', got {line!r}")
        task, variation = _split_task_variation(key.strip(), f"{path}:{number}")
        table.add_texts(task, variation, [text], f"{path}:{number}")


def _instructions_from_pickle(path: Path, table: InstructionTable) -> None:
    content = restricted_loads(path.read_bytes(), source=str(path))
    if not isinstance(content, dict) or not all(isinstance(v, dict) for v in content.values()):
        raise ValueError(f"instructions: {path}: expected {{task: {{variation: features or [str]}}}}, got {type(content).__name__}")
    for task, per_variation in content.items():
        for variation, value in per_variation.items():
            where = f"{path}[{task!r}][{variation!r}]"
            if isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value):
                table.add_texts(str(task), int(variation), value, where)
                continue
            features = _to_numpy(value)
            if features.ndim != 3 or not np.issubdtype(features.dtype, np.floating):
                raise ValueError(f"{where}: expected float features of shape (n, L, D), got {features.shape} {features.dtype}")
            table.features[(str(task), int(variation))] = features.astype(np.float32)


def _read_variation_descriptions(path: Path) -> list[str]:
    content = restricted_loads(path.read_bytes(), source=str(path))
    return _as_text_list(content, str(path))


def _variation_of_episode(episode_dir: Path) -> int:
    """RLBench: ``variation{V}/episodes/episodeN``; PerAct: ``variation_number.pkl``."""
    number_file = episode_dir / "variation_number.pkl"
    if number_file.is_file():
        value = restricted_loads(number_file.read_bytes(), source=str(number_file))
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
            raise ValueError(f"{number_file}: expected a pickled int, got {type(value).__name__}")
        return int(value)
    match = re.fullmatch(r"variation(\d+)", episode_dir.parent.parent.name)
    if match is None:
        raise ValueError(
            f"{episode_dir}: cannot tell the variation: no variation_number.pkl and the folder is not under "
            "'{task}/variation{V}/episodes/'"
        )
    return int(match.group(1))


def _task_of_episode(episode_dir: Path) -> str:
    """The task folder above ``{variation folder}/episodes/episodeN``."""
    if episode_dir.parent.name != "episodes":
        raise ValueError(
            f"{episode_dir}: expected the raw RLBench layout {{task}}/{{variationV | all_variations}}/episodes/episodeN"
        )
    return episode_dir.parent.parent.parent.name


def _instructions_from_raw_tree(root: Path, table: InstructionTable) -> None:
    for desc in sorted(root.rglob("variation_descriptions.pkl")):
        folder = desc.parent
        if folder.name.startswith("episode") and folder.parent.name == "episodes":
            task, variation = _task_of_episode(folder), _variation_of_episode(folder)
        else:
            match = re.fullmatch(r"variation(\d+)", folder.name)
            if match is None:
                raise ValueError(f"instructions: {desc} is neither in an episode folder nor in a 'variation{{V}}' folder")
            task, variation = folder.parent.name, int(match.group(1))
        key = (task, variation)
        if key in table.texts:
            continue  # PerAct repeats the descriptions in every episode of a variation
        table.add_texts(task, variation, _read_variation_descriptions(desc), str(desc))


class _InstructionResolver:
    """Instruction text (and feature sidecar) for each converted (task, variation)."""

    def __init__(self, table: InstructionTable | None, store_root: Path, summary: ConversionSummary) -> None:
        self._table = table
        self._store_root = store_root
        self._summary = summary
        self._warned: set[tuple[str, int]] = set()
        self._written: set[tuple[str, int]] = set()

    def resolve(self, task: str, variation: int, own_texts: Sequence[str] = ()) -> tuple[str, dict[str, Any]]:
        """``(instruction, meta entries)`` for one episode."""
        key = (task, variation)
        texts = list(own_texts)
        if not texts and self._table is not None:
            texts = self._table.texts.get(key, [])
        meta: dict[str, Any] = {}
        if self._table is not None and key in self._table.features:
            meta["instruction_features"] = self._write_features(key)
        if texts:
            meta["instruction_source"] = "text"
            meta["instructions"] = texts
            return texts[0], meta
        # No text exists (3DDA ships CLIP features only): a readable name, never a fake sentence.
        instruction = f"{task.replace('_', ' ')}, variation {variation}"
        meta["instruction_source"] = "features" if "instruction_features" in meta else "task_name"
        if key not in self._warned:
            self._warned.add(key)
            message = (
                f"no instruction text for {task}+{variation}; using {instruction!r}"
                + (" (the CLIP token features are stored in the episode meta)" if "instruction_features" in meta else "")
            )
            logger.warning(message)
            self._summary.warnings.append(message)
        return instruction, meta

    def _write_features(self, key: tuple[str, int]) -> str:
        relative = INSTRUCTION_FEATURES_DIR / f"{key[0]}+{key[1]}.npy"
        if key not in self._written:
            save_npy_atomic(self._store_root / relative, self._table.features[key])
            self._written.add(key)
        return relative.as_posix()


# ======================================================= packaged conversion
def _packaged_task_folders(src_root: Path, split: str) -> list[Path]:
    base = src_root / split if (src_root / split).is_dir() else src_root
    folders = sorted(p for p in base.iterdir() if p.is_dir() and "+" in p.name) if base.is_dir() else []
    if not folders:
        raise FileNotFoundError(
            f"no '{{task}}+{{variation}}' folders in {base}; expected 3DDA's layout ROOT/{{train,val}}/{{task}}+{{variation}}/ep{{N}}.dat"
        )
    return folders


def _episode_number(path: Path) -> int:
    match = re.fullmatch(r"ep(\d+)\.dat", path.name)
    if match is None:
        raise ValueError(f"{path}: expected a file named ep{{N}}.dat")
    return int(match.group(1))


def _select_tasks(found: Sequence[str], wanted: Sequence[str] | None, where: Path) -> set[str]:
    if wanted is None:
        return set(found)
    missing = sorted(set(wanted) - set(found))
    if missing:
        raise ValueError(f"tasks {missing} not found in {where}; available: {sorted(set(found))}")
    return set(wanted)


def convert_rlbench_packaged(
    src_root: str | os.PathLike,
    out_store: "str | os.PathLike | EpisodeStore",
    *,
    cameras: Sequence[str] = ("front",),
    instructions: str | os.PathLike | InstructionTable | None = None,
    tasks: Sequence[str] | None = None,
    split: str = "train",
    quaternion_order: str = RLBENCH_QUATERNION_ORDER,
    append: bool = False,
) -> ConversionSummary:
    """Convert 3DDA's packaged RLBench demos into keyframe-only episodes.

    Args:
        src_root: ``ROOT`` (with ``train/``, ``val/``) or one split folder.
        out_store: the store to write (created unless ``append``).
        cameras: camera names to keep, from the stored camera axis (single
            view: ``("front",)``).
        instructions: a source for :func:`load_instructions` (or a loaded
            table). 3DDA's CLIP feature pickle gives features but no text:
            the features go to ``meta/instruction_features/{task}+{v}.npy`` in
            the store, referenced by ``episode.meta["instruction_features"]``,
            and the instruction text falls back to the task name and
            variation (logged as a warning).
        tasks: only these tasks (default: all found).
        split: the split folder under ``src_root``.
        quaternion_order: the order of the stored quaternions; RLBench's is
            ``"xyzw"``. ``"wxyz"`` data are converted.
        append: add to an existing store.

    Returns:
        what was written.
    """
    from patchalign.data import Episode

    src_root = Path(src_root)
    folders = _packaged_task_folders(src_root, split)
    parsed = [(f, *_split_task_variation(f.name, str(f))) for f in folders]
    keep = _select_tasks([task for _, task, _ in parsed], tasks, src_root)
    table = instructions if isinstance(instructions, InstructionTable) or instructions is None else load_instructions(instructions)
    store = open_output_store(out_store, append=append, metadata={"source": "rlbench_packaged", "cameras": list(cameras)})
    summary = ConversionSummary(store_path=store.path)
    resolver = _InstructionResolver(table, store.path, summary)
    for folder, task, variation in parsed:
        if task not in keep:
            continue
        files = sorted(folder.glob("ep*.dat"), key=_episode_number)
        for file in files:
            demo = read_packaged_demo(file)
            instruction, instruction_meta = resolver.resolve(task, variation)
            episode = _packaged_episode(demo, task, variation, list(cameras), instruction, quaternion_order, Episode)
            episode.meta.update(instruction_meta)
            episode.meta.update(split=split, file=str(file.relative_to(src_root)))
            store.write_episode(episode)
            summary.count(task)
        logger.info("converted %s+%d: %d demos", task, variation, len(files))
    return summary


def _packaged_episode(
    demo: PackagedDemo,
    task: str,
    variation: int,
    cameras: list[str],
    instruction: str,
    quaternion_order: str,
    episode_cls: type,
) -> "Episode":
    index = demo.camera_index(cameras)
    k = demo.num_keyframes
    return episode_cls(
        rgb=rgb_from_signed(demo.rgb[:, index]),
        pcd=np.ascontiguousarray(demo.xyz[:, index], dtype=np.float32),
        proprio=poses_to_xyzw(demo.gripper, order=quaternion_order, name=f"{demo.path}: element 4 (gripper states)"),
        action=poses_to_xyzw(demo.action, order=quaternion_order, name=f"{demo.path}: element 2 (actions)"),
        instruction=instruction,
        task=task,
        cameras=cameras,
        seed=_episode_number(demo.path),
        keyframes=np.arange(k, dtype=np.int64),
        meta={
            "source": "rlbench_packaged",
            "variation": variation,
            "keyframe_only": True,
            "quaternion_order_in": quaternion_order,
        },
    )


# ================================================================ raw demos
class RLBenchDemoStandIn:
    """Takes the place of ``rlbench.demo.Demo`` when unpickling (no rlbench needed)."""

    @property
    def observations(self) -> list[Any]:
        obs = self.__dict__.get("_observations")
        if not isinstance(obs, list):
            raise ValueError("the pickled Demo has no list of observations ('_observations')")
        return obs


class RLBenchObservationStandIn:
    """Takes the place of ``rlbench.backend.observation.Observation``; keeps every attribute."""


def _rlbench_resolver(module: str, name: str) -> type | None:
    if module.split(".")[0] != "rlbench":
        return None
    if name == "Demo":
        return RLBenchDemoStandIn
    if name == "Observation":
        return RLBenchObservationStandIn
    return None


def read_low_dim_obs(path: str | os.PathLike) -> list[Any]:
    """Unpickle RLBench's ``low_dim_obs.pkl`` without the rlbench package.

    Returns:
        the observations (stand-ins with RLBench's attributes:
        ``gripper_pose`` (7,), ``gripper_open``, ``joint_velocities`` (J,),
        ``misc`` dict with the camera parameters).
    """
    path = Path(path)
    content = restricted_loads(path.read_bytes(), source=str(path), resolver=_rlbench_resolver)
    if isinstance(content, RLBenchDemoStandIn):
        observations = content.observations
    elif isinstance(content, list):
        observations = content
    else:
        raise ValueError(f"{path}: expected a pickled rlbench Demo (or a list of observations), got {type(content).__name__}")
    if not observations:
        raise ValueError(f"{path}: the demo has no observations")
    for i, obs in enumerate(observations):
        for attribute in ("gripper_pose", "gripper_open", "joint_velocities", "misc"):
            if getattr(obs, attribute, None) is None:
                raise ValueError(f"{path}: observation {i} has no '{attribute}'")
    return observations


def decode_rlbench_depth(image: np.ndarray, near: float, far: float) -> np.ndarray:
    """RLBench's RGB-encoded depth PNG -> metric depth.

    Args:
        image: ``(H, W, 3)`` uint8, a 24-bit integer per pixel (R high byte).
        near: the camera's near plane (m).
        far: the camera's far plane (m).

    Returns:
        ``(H, W)`` float64 depth along the optical axis (m).
    """
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"depth image: expected (H, W, 3) uint8 with the depth packed in RGB, got {img.shape} {img.dtype}")
    if not (math.isfinite(near) and math.isfinite(far) and 0 <= near < far):
        raise ValueError(f"depth image: expected 0 <= near < far, got near={near}, far={far}")
    packed = (img[..., 0].astype(np.int64) << 16) | (img[..., 1].astype(np.int64) << 8) | img[..., 2].astype(np.int64)
    normalised = packed / RLBENCH_DEPTH_SCALE
    return near + normalised * (far - near)


def rlbench_camera_to_opencv(intrinsics: np.ndarray, extrinsics: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RLBench/PyRep camera matrices -> the OpenCV convention of the contracts.

    PyRep's intrinsics carry negative focal lengths (its camera x and y point
    opposite to OpenCV's). Flipping those axes, ``F = diag(sign fx, sign fy, 1)``,
    gives ``K F`` with positive focal lengths and the camera-to-world rotation
    ``R F``; the back-projected points are unchanged.

    Args:
        intrinsics: ``(3, 3)`` as stored in ``misc['{cam}_camera_intrinsics']``.
        extrinsics: ``(4, 4)`` camera-to-world, ``misc['{cam}_camera_extrinsics']``.

    Returns:
        ``(K (3, 3), E (4, 4))`` float64 OpenCV intrinsics and camera-to-world.
    """
    k = np.asarray(intrinsics, dtype=np.float64)
    e = np.asarray(extrinsics, dtype=np.float64)
    if k.shape != (3, 3) or e.shape != (4, 4):
        raise ValueError(f"camera: expected intrinsics (3, 3) and extrinsics (4, 4), got {k.shape} and {e.shape}")
    if not (np.isfinite(k).all() and np.isfinite(e).all()):
        raise ValueError("camera: intrinsics/extrinsics contain NaN or inf")
    if abs(k[0, 1]) > 1e-9 or abs(k[1, 0]) > 1e-9 or not np.allclose(k[2], [0.0, 0.0, 1.0]) or k[0, 0] == 0 or k[1, 1] == 0:
        raise ValueError(f"camera: intrinsics are not a pinhole matrix [[fx,0,cx],[0,fy,cy],[0,0,1]]: {k.tolist()}")
    rotation = e[:3, :3]
    if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-4) or not np.allclose(e[3], [0, 0, 0, 1]):
        raise ValueError("camera: extrinsics are not a rigid camera-to-world transform")
    flip = np.diag([np.sign(k[0, 0]), np.sign(k[1, 1]), 1.0])
    k_cv = k @ flip
    e_cv = e.copy()
    e_cv[:3, :3] = rotation @ flip
    return k_cv, e_cv


@dataclass
class RawDemo:
    """One raw RLBench demo (low-dim data loaded, images read on demand).

    Attributes:
        folder: the ``episodeN`` folder.
        task: task name.
        variation: variation index.
        number: N of ``episodeN``.
        descriptions: the variation's instructions (may be empty).
        poses: ``(T, 8)`` float64 gripper pose + open state (quaternion as stored).
        joint_velocities: ``(T, J)`` rad/s.
        misc: per-frame ``misc`` dicts (camera parameters).
    """

    folder: Path
    task: str
    variation: int
    number: int
    descriptions: list[str]
    poses: np.ndarray
    joint_velocities: np.ndarray
    misc: list[dict[str, Any]]

    @property
    def num_frames(self) -> int:
        return int(self.poses.shape[0])

    def camera(self, camera: str, frame: int) -> tuple[np.ndarray, np.ndarray, float, float]:
        """OpenCV ``(K (3,3), E (4,4))`` and ``(near, far)`` of ``camera`` at ``frame``."""
        misc = self.misc[frame]
        keys = [f"{camera}_camera_{part}" for part in ("intrinsics", "extrinsics", "near", "far")]
        missing = [key for key in keys if key not in misc]
        if missing:
            raise ValueError(f"{self.folder}: observation {frame} misc lacks {missing} (camera {camera!r} not recorded?)")
        k, e = rlbench_camera_to_opencv(misc[keys[0]], misc[keys[1]])
        return k, e, float(misc[keys[2]]), float(misc[keys[3]])

    def rgb(self, camera: str, frame: int) -> np.ndarray:
        """``(H, W, 3)`` uint8 image of ``camera`` at ``frame``."""
        img = _read_png(self.folder / f"{camera}_rgb" / f"{frame}.png")
        if img.ndim != 3 or img.shape[2] < 3:
            raise ValueError(f"{self.folder / f'{camera}_rgb' / f'{frame}.png'}: expected an RGB image, got shape {img.shape}")
        return img[..., :3]

    def depth(self, camera: str, frame: int) -> np.ndarray:
        """``(H, W)`` float64 metric depth of ``camera`` at ``frame``."""
        path = self.folder / f"{camera}_depth" / f"{frame}.png"
        img = _read_png(path)
        _, _, near, far = self.camera(camera, frame)
        try:
            return decode_rlbench_depth(img, near, far)
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from err


def _read_png(path: Path) -> np.ndarray:
    from PIL import Image

    if not path.is_file():
        raise FileNotFoundError(f"missing image {path}")
    with Image.open(path) as img:
        img.load()
        if img.mode not in ("RGB", "RGBA", "L"):
            img = img.convert("RGB")
        return np.asarray(img)


def read_raw_demo(episode_dir: str | os.PathLike) -> RawDemo:
    """Read the low-dim part of one raw RLBench demo folder ``episodeN``.

    The task and variation come from the layout
    ``{task}/{variationV | all_variations}/episodes/episodeN`` (PerAct's
    ``variation_number.pkl`` when present); the instructions from
    ``variation_descriptions.pkl`` in the episode folder (PerAct) or in the
    variation folder (RLBench).
    """
    folder = Path(episode_dir)
    match = re.fullmatch(r"episode(\d+)", folder.name)
    if match is None:
        raise ValueError(f"{folder}: expected a folder named episode{{N}}")
    observations = read_low_dim_obs(folder / "low_dim_obs.pkl")
    poses = []
    velocities = []
    for i, obs in enumerate(observations):
        pose = np.asarray(obs.gripper_pose, dtype=np.float64).reshape(-1)
        if pose.shape != (7,):
            raise ValueError(f"{folder}: observation {i}: gripper_pose should have 7 values (xyz + quaternion xyzw), got {pose.shape}")
        poses.append(np.concatenate([pose, [float(obs.gripper_open)]]))
        velocities.append(np.asarray(obs.joint_velocities, dtype=np.float64).reshape(-1))
    if len({v.shape for v in velocities}) != 1:
        raise ValueError(f"{folder}: joint_velocities change length between observations")
    descriptions: list[str] = []
    for candidate in (folder / "variation_descriptions.pkl", folder.parent.parent / "variation_descriptions.pkl"):
        if candidate.is_file():
            descriptions = _read_variation_descriptions(candidate)
            break
    return RawDemo(
        folder=folder,
        task=_task_of_episode(folder),
        variation=_variation_of_episode(folder),
        number=int(match.group(1)),
        descriptions=descriptions,
        poses=np.stack(poses),
        joint_velocities=np.stack(velocities),
        misc=[dict(obs.misc) for obs in observations],
    )


def _resize_frame(
    rgb: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray, size: tuple[int, int] | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Resize one camera frame to ``size = (H, W)``; intrinsics follow.

    RGB is resampled bilinearly, depth by nearest neighbour (blending depths
    across an edge invents points in mid-air). PIL maps output pixel j to
    input coordinate ``(j + 0.5) s - 0.5`` (s = input / output size), hence
    ``f' = f / s`` and ``c' = (c + 0.5) / s - 0.5`` in the pixel-index
    convention.
    """
    h, w = depth.shape
    if size is None or tuple(size) == (h, w):
        return rgb, depth, intrinsics
    from PIL import Image

    out_h, out_w = int(size[0]), int(size[1])
    if out_h < 1 or out_w < 1:
        raise ValueError(f"image_size: expected positive (H, W), got {size}")
    rgb_out = np.asarray(Image.fromarray(rgb).resize((out_w, out_h), Image.Resampling.BILINEAR))
    depth_out = np.asarray(Image.fromarray(depth.astype(np.float32), mode="F").resize((out_w, out_h), Image.Resampling.NEAREST))
    sx, sy = w / out_w, h / out_h
    k = intrinsics.copy()
    k[0, 0], k[1, 1] = k[0, 0] / sx, k[1, 1] / sy
    k[0, 2], k[1, 2] = (k[0, 2] + 0.5) / sx - 0.5, (k[1, 2] + 0.5) / sy - 0.5
    return rgb_out, depth_out.astype(np.float64), k


def _raw_episode(
    demo: RawDemo,
    cameras: list[str],
    image_size: tuple[int, int] | None,
    quaternion_order: str,
    velocity_atol: float,
    rest_cooldown: int,
    episode_cls: type,
) -> "Episode":
    from patchalign.data.episode import pcd_from_depth

    keyframes = discover_keyframes(
        demo.poses[:, 7], demo.joint_velocities, velocity_atol=velocity_atol, rest_cooldown=rest_cooldown
    )
    if keyframes.size == 0:
        raise ValueError(f"{demo.folder}: a demo of {demo.num_frames} frame(s) has no keyframe")
    obs_frames = keyframe_observation_frames(keyframes)
    poses = poses_to_xyzw(demo.poses, order=quaternion_order, name=f"{demo.folder / 'low_dim_obs.pkl'}: gripper_pose")
    rgb_frames, depth_frames, extrinsics = [], [], []
    intrinsics: list[np.ndarray] = []
    for t, frame in enumerate(obs_frames):
        rgbs, depths, extr = [], [], []
        for c, camera in enumerate(cameras):
            k, e, _, _ = demo.camera(camera, int(frame))
            rgb, depth, k = _resize_frame(demo.rgb(camera, int(frame)), demo.depth(camera, int(frame)), k, image_size)
            if rgb.shape[:2] != depth.shape:
                raise ValueError(f"{demo.folder}: {camera} frame {frame}: rgb {rgb.shape[:2]} and depth {depth.shape} differ in size")
            if t == 0:
                intrinsics.append(k)
            elif not np.allclose(k, intrinsics[c], rtol=1e-6, atol=1e-6):
                raise ValueError(f"{demo.folder}: {camera} intrinsics change between frames; expected a fixed camera model")
            rgbs.append(rgb.transpose(2, 0, 1))
            depths.append(depth)
            extr.append(e)
        rgb_frames.append(np.stack(rgbs))
        depth_frames.append(np.stack(depths))
        extrinsics.append(np.stack(extr))
    depth_arr = np.stack(depth_frames).astype(np.float32)
    intr_arr = np.stack(intrinsics)
    extr_arr = np.stack(extrinsics)
    return episode_cls(
        rgb=np.ascontiguousarray(np.stack(rgb_frames), dtype=np.uint8),
        pcd=pcd_from_depth(depth_arr, intr_arr, extr_arr),
        proprio=poses[obs_frames],
        action=poses[keyframes],
        instruction="",
        task=demo.task,
        cameras=cameras,
        seed=demo.number,
        keyframes=np.arange(keyframes.size, dtype=np.int64),
        intrinsics=intr_arr,
        extrinsics=extr_arr,
        depth=depth_arr,
        meta={
            "source": "rlbench_raw",
            "variation": demo.variation,
            "keyframe_only": True,
            "quaternion_order_in": quaternion_order,
            "observation_frames": obs_frames.tolist(),
            "keyframe_frames": keyframes.tolist(),
            "num_demo_frames": demo.num_frames,
        },
    )


def convert_rlbench_raw(
    src: str | os.PathLike,
    out_store: "str | os.PathLike | EpisodeStore",
    *,
    cameras: Sequence[str] = ("front",),
    image_size: tuple[int, int] | None = None,
    tasks: Sequence[str] | None = None,
    instructions: str | os.PathLike | InstructionTable | None = None,
    quaternion_order: str = RLBENCH_QUATERNION_ORDER,
    velocity_atol: float = DEFAULT_VELOCITY_ATOL,
    rest_cooldown: int = DEFAULT_REST_COOLDOWN,
    append: bool = False,
) -> ConversionSummary:
    """Convert raw RLBench demos into keyframe-only episodes.

    Every ``episodeN`` folder with a ``low_dim_obs.pkl`` below ``src`` is
    read; keyframes come from :func:`discover_keyframes`; frame t observes
    the scene at ``[0, k_0, ..., k_{K-2}][t]`` and targets the pose at
    ``k_t``. The point clouds are back-projected from the depth PNGs with the
    recorded camera parameters (converted to OpenCV).

    Args:
        src: a folder of raw demos (``{task}/{variationV}/episodes/episodeN``).
        out_store: the store to write (created unless ``append``).
        cameras: RLBench camera names (``front``, ``wrist``, ``left_shoulder``,
            ``right_shoulder``, ``overhead``).
        image_size: ``(H, W)`` to resize to; default: as recorded.
        tasks: only these tasks (default: all found).
        instructions: used when a demo has no ``variation_descriptions.pkl``.
        quaternion_order: order of the stored quaternions (RLBench: xyzw).
        velocity_atol, rest_cooldown: the keyframe rule's parameters.
        append: add to an existing store.
    """
    from patchalign.data import Episode

    src = Path(src)
    folders = sorted({p.parent for p in src.rglob("low_dim_obs.pkl")}, key=lambda p: (str(p.parent), _number(p.name)))
    if not folders:
        raise FileNotFoundError(f"no episode folders with low_dim_obs.pkl below {src}")
    keep = _select_tasks([_task_of_episode(f) for f in folders], tasks, src)
    table = instructions if isinstance(instructions, InstructionTable) or instructions is None else load_instructions(instructions)
    store = open_output_store(out_store, append=append, metadata={"source": "rlbench_raw", "cameras": list(cameras)})
    summary = ConversionSummary(store_path=store.path)
    resolver = _InstructionResolver(table, store.path, summary)
    for folder in folders:
        if _task_of_episode(folder) not in keep:
            continue
        demo = read_raw_demo(folder)
        episode = _raw_episode(demo, list(cameras), image_size, quaternion_order, velocity_atol, rest_cooldown, Episode)
        instruction, instruction_meta = resolver.resolve(demo.task, demo.variation, demo.descriptions)
        episode.instruction = instruction
        episode.meta.update(instruction_meta)
        episode.meta["folder"] = str(folder.relative_to(src)) if folder != src else folder.name
        store.write_episode(episode)
        summary.count(demo.task)
    return summary


def _number(name: str) -> int:
    digits = re.sub(r"\D", "", name)
    return int(digits) if digits else -1

