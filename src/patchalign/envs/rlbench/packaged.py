"""3D Diffuser Actor's packaged RLBench demos (``ROOT/{train,val}/{task}+{variation}/ep{N}.dat``;
layout in :mod:`.format`) -> keyframe episodes."""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from patchalign.envs.conversion import ConversionSummary, open_output_store, restricted_loads
from patchalign.envs.rlbench.format import RLBENCH_QUATERNION_ORDER, poses_to_xyzw, rgb_from_signed, select_tasks, to_numpy
from patchalign.envs.rlbench.instructions import InstructionResolver, InstructionTable, load_instructions, split_task_variation
from patchalign.errors import InputNotFoundError, InvalidInputError

if TYPE_CHECKING:
    from patchalign.data import Episode, EpisodeStore

logger = logging.getLogger(__name__)

_PACKAGED_ELEMENTS = "[frame_ids, obs (K,ncam,2,3,H,W), actions K x (1,8), camera dicts, gripper K x (1,8), trajectories]"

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
            raise InvalidInputError(f"{self.path}: cameras {missing} are not stored; this demo has "
                                    f"{list(self.cameras)}")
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
        raise InvalidInputError(
            f"{path}: not a blosc-compressed packaged demo ({type(err).__name__}: {err}); the file may be truncated "
            f"({len(raw)} bytes)"
        ) from err
    content = restricted_loads(data, source=str(path))
    return _validate_packaged(content, path)


def _validate_packaged(content: Any, path: Path) -> PackagedDemo:
    if not isinstance(content, (list, tuple)) or len(content) != 6:
        got = f"{len(content)} elements" if isinstance(content, (list, tuple)) else type(content).__name__
        raise InvalidInputError(f"{path}: expected a 6-element list {_PACKAGED_ELEMENTS}, got {got}")
    frame_ids_raw, obs_raw, actions_raw, cams_raw, gripper_raw, traj_raw = content
    obs = to_numpy(obs_raw)
    if obs.ndim != 6 or obs.shape[2] != 2 or obs.shape[3] != 3:
        raise InvalidInputError(f"{path}: element 1 (observations): expected shape (K, ncam, 2, 3, H, W), got "
                                f"{obs.shape}")
    k, ncam = obs.shape[:2]
    if k < 1:
        raise InvalidInputError(f"{path}: element 1 (observations): the demo has no keyframes")
    frame_ids = np.asarray(list(frame_ids_raw), dtype=np.int64)
    if frame_ids.shape != (k,):
        raise InvalidInputError(f"{path}: element 0 (frame ids): expected {k} ids (K of element 1), got "
                                f"{frame_ids.shape[0]}")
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
        raise InvalidInputError(f"{path}: {what}: expected a list of K={k} poses of shape (1, 8), got {got}")
    rows = []
    for i, item in enumerate(items):
        arr = to_numpy(item)
        if arr.size != 8:
            raise InvalidInputError(f"{path}: {what}: item {i} should have shape (1, 8), got {arr.shape}")
        rows.append(arr.reshape(8))
    return np.stack(rows).astype(np.float32)


def _camera_names(dicts: Any, k: int, ncam: int, path: Path) -> tuple[str, ...]:
    if not isinstance(dicts, (list, tuple)) or len(dicts) not in (k, k + 1) or not all(isinstance(d, dict) for d in dicts):
        got = len(dicts) if isinstance(dicts, (list, tuple)) else type(dicts).__name__
        raise InvalidInputError(f"{path}: element 3 (camera dicts): expected K+1={k + 1} dicts {{camera: (u, v)}}, got "
                                f"{got}")
    names = tuple(str(c) for c in dicts[0])
    if len(names) != ncam:
        raise InvalidInputError(
            f"{path}: element 3 (camera dicts) names {len(names)} cameras {list(names)}, but element 1 has ncam={ncam}"
        )
    return names


def _trajectories(items: Any, k: int, path: Path) -> list[np.ndarray]:
    if not isinstance(items, (list, tuple)) or len(items) not in (0, k):
        got = len(items) if isinstance(items, (list, tuple)) else type(items).__name__
        raise InvalidInputError(f"{path}: element 5 (trajectories): expected K={k} arrays (N_i, 8) or none, got {got}")
    out = []
    for i, item in enumerate(items):
        arr = to_numpy(item).astype(np.float32)
        if arr.ndim != 2 or arr.shape[1] != 8:
            raise InvalidInputError(f"{path}: element 5 (trajectories): item {i} should have shape (N, 8), got "
                                    f"{arr.shape}")
        out.append(arr)
    return out


# ======================================================= packaged conversion
def _packaged_task_folders(src_root: Path, split: str) -> list[Path]:
    base = src_root / split if (src_root / split).is_dir() else src_root
    folders = sorted(p for p in base.iterdir() if p.is_dir() and "+" in p.name) if base.is_dir() else []
    if not folders:
        raise InputNotFoundError(
            f"no '{{task}}+{{variation}}' folders in {base}; expected 3DDA's layout "
            f"ROOT/{{train,val}}/{{task}}+{{variation}}/ep{{N}}.dat"
        )
    return folders


def _episode_number(path: Path) -> int:
    match = re.fullmatch(r"ep(\d+)\.dat", path.name)
    if match is None:
        raise InvalidInputError(f"{path}: expected a file named ep{{N}}.dat")
    return int(match.group(1))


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
    parsed = [(f, *split_task_variation(f.name, str(f))) for f in folders]
    keep = select_tasks([task for _, task, _ in parsed], tasks, src_root)
    table = instructions if isinstance(instructions, InstructionTable) or instructions is None else load_instructions(instructions)
    store = open_output_store(out_store, append=append, metadata={"source": "rlbench_packaged", "cameras": list(cameras)})
    summary = ConversionSummary(store_path=store.path)
    resolver = InstructionResolver(table, store.path, summary)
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
