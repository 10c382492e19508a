"""The on-disk episode store: one zarr v3 group per demonstration.

Every benchmark reader writes :class:`~patchalign.data.episode.Episode` objects
here, and the training samplers read them back; this is the split between
"replay buffer" and "dataset" (``docs/contracts.md``, "Episode store").

Layout::

    ROOT/store.json                 format name + version, creation time, free metadata
    ROOT/episodes/ep_000000/        one zarr v3 group per episode
        zarr.json                   group attributes: task, instruction, seed, cameras,
                                    num_frames, image_size, keyframes, meta, array schema
        rgb/  pcd/  depth/          image arrays, one compressed chunk per (frame, camera)
        proprio/  action/  ...      small arrays, one chunk each
    ROOT/episodes/.tmp-*/           episodes being written (ignored by readers)

Writes are atomic: an episode is written into a ``.tmp-*`` folder and renamed
into place, so a crash leaves a temp folder (cleaned on a later write), never
a half episode. Opening a store checks every episode's metadata and array
headers (no bulk data is read), so a damaged episode is reported by path
before training starts rather than as a crash hours in. Image chunks are one
frame of one camera, so a training sample reads exactly the pixels it needs.
"""

from __future__ import annotations

import datetime as _dt
import errno
import json
import logging
import os
import re
import shutil
import socket
import struct
import uuid
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numcodecs.blosc
import numpy as np
import zarr
from zarr.codecs import BloscCodec

from patchalign.data.episode import POSE_DIM, Episode, pcd_from_depth
from patchalign.errors import InputExistsError, InputNotFoundError, InvalidInputError

logger = logging.getLogger(__name__)

STORE_FORMAT = "patchalign.episode_store"
STORE_VERSION = 1
STORE_FILE = "store.json"
EPISODES_DIR = "episodes"
TEMP_PREFIX = ".tmp-"
_EPISODE_RE = re.compile(r"^ep_(\d{6,})$")
# Flat chunk file names ("c.3.0.0.0.0") keep one directory per array instead
# of a directory tree per chunk; fewer inodes and faster listing.
_CHUNK_KEY_ENCODING = {"name": "default", "separator": "."}
# write_empty_chunks: zarr 3 skips chunks equal to the fill value by default
# (an all-black frame would not be written); we write every chunk so that a
# missing chunk file always means damage, never "zeros".
_ARRAY_CONFIG = {"write_empty_chunks": True}

OnCorrupt = Literal["raise", "skip"]


class CorruptEpisodeError(InvalidInputError):
    """An episode folder in a store is damaged (missing array, bad metadata...)."""


def _corrupt(folder: Path, problem: str) -> CorruptEpisodeError:
    return CorruptEpisodeError(f"corrupt episode {folder}: {problem}")


@dataclass(frozen=True)
class EpisodeMeta:
    """What the store knows about an episode without reading its arrays.

    Attributes:
        index: position in the store (``store[index]``).
        name: folder name, e.g. ``"ep_000012"``.
        path: the episode's zarr group folder.
        task, instruction, seed, cameras: as in :class:`Episode`.
        num_frames: T.
        image_size: (H, W) in pixels.
        keyframes: sorted frame indices, or ``None`` (every frame a keyframe).
        arrays: stored array name -> shape.
        dtypes: stored array name -> numpy dtype name.
        meta: the episode's free metadata.
    """

    index: int
    name: str
    path: Path
    task: str
    instruction: str
    seed: int
    num_frames: int
    cameras: tuple[str, ...]
    image_size: tuple[int, int]
    keyframes: tuple[int, ...] | None
    arrays: dict[str, tuple[int, ...]]
    dtypes: dict[str, str] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def has_pcd(self) -> bool:
        """True when a point cloud is stored (else it is computed from depth)."""
        return "pcd" in self.arrays


@dataclass(frozen=True)
class SkippedEpisode:
    """An episode left out by ``EpisodeStore.open(..., on_corrupt="skip")``."""

    path: Path
    reason: str


# ------------------------------------------------------------- array schema
# name -> (dims, chunk rule, dtype rule). Dims use the symbols T, ncam, H, W,
# A (env action width); "image" arrays are chunked per (frame, camera).
_SCHEMA: dict[str, tuple[tuple[str | int, ...], bool, str]] = {
    "rgb": (("T", "ncam", 3, "H", "W"), True, "uint8"),
    "pcd": (("T", "ncam", 3, "H", "W"), True, "float32"),
    "depth": (("T", "ncam", "H", "W"), True, "float"),
    "proprio": (("T", POSE_DIM), False, "float32"),
    "action": (("T", POSE_DIM), False, "float32"),
    "intrinsics": (("ncam", 3, 3), False, "float"),
    "extrinsics": (("T", "ncam", 4, 4), False, "float"),
    "env_action": (("T", "A"), False, "any"),
}
_REQUIRED_ARRAYS = ("rgb", "proprio", "action")
_REQUIRED_ATTRS: dict[str, type | tuple[type, ...]] = {
    "task": str,
    "instruction": str,
    "seed": int,
    "cameras": list,
    "num_frames": int,
    "image_size": list,
    "arrays": dict,
    "meta": dict,
}


def _compressor(dtype: np.dtype) -> BloscCodec:
    # Decode speed is what training pays for, on every sample. Images (uint8): zstd,
    # fast to decode and much smaller than lz4. Floats (pcd, depth, poses): lz4 with
    # byte shuffle, which decodes faster than zstd for a little more disk.
    if dtype.itemsize == 1:
        return BloscCodec(cname="zstd", clevel=3, shuffle="noshuffle", typesize=1)
    return BloscCodec(cname="lz4", clevel=5, shuffle="shuffle", typesize=dtype.itemsize)


class _EpisodeHandle:
    """Lazy access to one stored episode: cached zarr group, headers and small arrays."""

    def __init__(self, meta: EpisodeMeta) -> None:
        self.meta = meta
        self._group: zarr.Group | None = None
        self._arrays: dict[str, zarr.Array] = {}
        self._pid = -1
        self._low_dim: dict[str, np.ndarray] | None = None
        self._direct: dict[str, bool] = {}

    def __getstate__(self) -> dict[str, Any]:
        # Open zarr objects stay in their process (spawned DataLoader workers
        # pickle the dataset); the cached small arrays travel along.
        return {**self.__dict__, "_group": None, "_arrays": {}, "_pid": -1}

    def array(self, name: str) -> zarr.Array:
        # DataLoader workers are forked: reopen in each process instead of
        # sharing zarr objects across a fork.
        if self._pid != os.getpid():
            self._group, self._arrays, self._pid = None, {}, os.getpid()
        if name not in self._arrays:
            if self._group is None:
                self._group = zarr.open_group(str(self.meta.path), mode="r")
            self._arrays[name] = self._group[name]
        return self._arrays[name]

    def read(self, name: str) -> np.ndarray:
        """The whole array ``name``."""
        self.check_chunks(name)
        return np.asarray(self.array(name)[...])

    def read_frames(self, name: str, frames: np.ndarray, cams: np.ndarray) -> np.ndarray:
        """``(F, C, ...)`` block of a per-frame array for the given frames x cameras."""
        if self._can_read_directly(name):
            return self._read_chunks_directly(name, frames, cams)
        self.check_chunks(name, frames.tolist(), cams.tolist())
        return np.asarray(self.array(name).oindex[frames, cams])

    def _can_read_directly(self, name: str) -> bool:
        """Whether ``name`` has exactly the chunk layout and codecs this module writes.

        Then a chunk is one blosc frame of one (frame, camera) slice, and
        reading the file and decompressing it is much faster than a trip
        through zarr's async machinery (which dominates small reads).
        """
        if name not in self._direct:
            header = _read_json(self.meta.path / name / "zarr.json", self.meta.path, f"array '{name}'")
            codecs = header.get("codecs", [])
            shape = self.meta.arrays[name]
            chunk_shape = header.get("chunk_grid", {}).get("configuration", {}).get("chunk_shape")
            self._direct[name] = (
                len(codecs) == 2
                and codecs[0].get("name") == "bytes"
                and codecs[0].get("configuration", {}).get("endian", "little") == "little"
                and codecs[1].get("name") == "blosc"
                and chunk_shape == [1, 1, *shape[2:]]
                and not header.get("storage_transformers")
            )
        return self._direct[name]

    def _read_chunks_directly(self, name: str, frames: np.ndarray, cams: np.ndarray) -> np.ndarray:
        shape = self.meta.arrays[name]
        tail = tuple(shape[2:])
        dtype = np.dtype(self.meta.dtypes[name])
        stored = dtype.newbyteorder("<")  # the "bytes" codec's endianness
        expected = dtype.itemsize * int(np.prod(tail))
        out = np.empty((len(frames), len(cams), *tail), dtype=dtype)
        zeros = ".0" * len(tail)
        folder = self.meta.path / name
        for i, t in enumerate(frames.tolist()):
            for j, c in enumerate(cams.tolist()):
                chunk = folder / f"c.{t}.{c}{zeros}"
                try:
                    raw = _decompress_chunk(chunk.read_bytes(), expected)
                except FileNotFoundError:
                    raise _corrupt(self.meta.path, f"array '{name}' is missing chunk {chunk.name}") from None
                except ValueError as err:
                    raise _corrupt(self.meta.path, f"chunk {name}/{chunk.name} does not decompress ({err})") from None
                out[i, j] = np.frombuffer(raw, dtype=stored).reshape(tail)
        return out

    def low_dim(self) -> dict[str, np.ndarray]:
        """proprio, action (and intrinsics/extrinsics when stored), read once."""
        if self._low_dim is None:
            names = [n for n in ("proprio", "action", "intrinsics", "extrinsics") if n in self.meta.arrays]
            self._low_dim = {n: self.read(n) for n in names}
        return self._low_dim

    def check_chunks(self, name: str, frames: Sequence[int] | None = None, cams: Sequence[int] | None = None) -> None:
        """Raise if a chunk file of ``name`` is missing (zarr would return fill values)."""
        shape = self.meta.arrays[name]
        per_frame = _SCHEMA[name][1]
        folder = self.meta.path / name
        if not per_frame:
            coords = [(0,) * len(shape)]
        else:
            frames = range(shape[0]) if frames is None else frames
            cams = range(shape[1]) if cams is None else cams
            tail = (0,) * (len(shape) - 2)
            coords = [(int(t), int(c), *tail) for t in frames for c in cams]
        for coord in coords:
            chunk = folder / ("c." + ".".join(str(i) for i in coord))
            if not chunk.is_file():
                raise _corrupt(self.meta.path, f"array '{name}' is missing chunk {chunk.name}")


def _decompress_chunk(buffer: bytes, expected: int) -> bytes:
    """Decompress one blosc chunk of ``expected`` bytes, or raise ``ValueError``.

    Blosc trusts its 16-byte header: a truncated file can decompress to
    garbage without an error, so the header's sizes are checked first.
    """
    if len(buffer) < 16:
        raise ValueError(f"{len(buffer)} bytes is shorter than a blosc header")
    # Blosc 1 header: version, versionlz, flags, typesize (1 byte each), then
    # uint32 little-endian nbytes, blocksize, cbytes.
    nbytes, _, cbytes = struct.unpack_from("<III", buffer, 4)
    if cbytes != len(buffer):
        raise ValueError(f"the file holds {len(buffer)} bytes, its header says {cbytes} (truncated?)")
    if nbytes != expected:
        raise ValueError(f"it decodes to {nbytes} bytes, expected {expected}")
    try:
        return numcodecs.blosc.decompress(buffer)
    except RuntimeError as err:
        raise ValueError(str(err)) from None


class EpisodeStore:
    """A folder of episodes (see the module docstring for the layout).

    Build with :meth:`create` or :meth:`open`, not the constructor.

    Attributes:
        path: the store's root folder.
        metadata: the free metadata dict of ``store.json``.
        skipped: episodes left out by ``on_corrupt="skip"``.
    """

    def __init__(self, path: Path, info: dict[str, Any], on_corrupt: OnCorrupt) -> None:
        self.path = path
        self._info = info
        self._on_corrupt = on_corrupt
        self._handles: list[_EpisodeHandle] = []
        self.skipped: list[SkippedEpisode] = []
        self._next_number = 0
        self.refresh()

    # ---------------------------------------------------------- construction
    @classmethod
    def create(
        cls, path: str | os.PathLike, *, exist_ok: bool = False, metadata: dict[str, Any] | None = None
    ) -> "EpisodeStore":
        """Create an empty store at ``path``.

        Args:
            path: the root folder (created, with parents).
            exist_ok: open an existing store instead of failing (``metadata``
                entries are then merged into its metadata).
            metadata: free JSON metadata (e.g. the collection settings).

        Raises:
            FileExistsError: the store exists and ``exist_ok`` is False, or the
                folder is not empty and is not a store.
        """
        root = Path(path)
        if (root / STORE_FILE).exists():
            if not exist_ok:
                raise InputExistsError(f"an episode store already exists at {root} (pass exist_ok=True to reuse it)")
            store = cls.open(root)
            if metadata:
                store.update_metadata(**metadata)
            return store
        if root.exists() and any(root.iterdir()):
            raise InputExistsError(
                f"{root} exists, is not empty and has no {STORE_FILE}; refusing to turn it into a store"
            )
        _check_json(metadata or {}, "store metadata")
        (root / EPISODES_DIR).mkdir(parents=True, exist_ok=True)
        info = {
            "format": STORE_FORMAT,
            "version": STORE_VERSION,
            "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "metadata": dict(metadata or {}),
        }
        _write_json_atomic(root / STORE_FILE, info)
        return cls(root, info, "raise")

    @classmethod
    def open(cls, path: str | os.PathLike, *, on_corrupt: OnCorrupt = "raise") -> "EpisodeStore":
        """Open an existing store and check every episode's metadata.

        Args:
            path: the root folder.
            on_corrupt: ``"raise"`` fails on the first damaged episode;
                ``"skip"`` logs a warning, leaves it out and lists it in
                :attr:`skipped`.

        Raises:
            FileNotFoundError: no store at ``path``.
            ValueError: ``store.json`` is not an episode store of a known version.
            CorruptEpisodeError: a damaged episode, with its path (``"raise"``).
        """
        if on_corrupt not in ("raise", "skip"):
            raise ValueError(f"on_corrupt must be 'raise' or 'skip', got {on_corrupt!r}")
        root = Path(path)
        if not root.is_dir():
            raise InputNotFoundError(
                f"no episode store at {root}: the folder does not exist "
                f"(expected {root}/{STORE_FILE} and {root}/{EPISODES_DIR}/)"
            )
        info_path = root / STORE_FILE
        if not info_path.is_file():
            raise InputNotFoundError(
                f"no episode store at {root}: {STORE_FILE} is missing (create one with EpisodeStore.create)"
            )
        try:
            info = json.loads(info_path.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise InvalidInputError(f"{info_path} is not valid JSON: {err}") from err
        if not isinstance(info, dict) or info.get("format") != STORE_FORMAT:
            found = info.get("format") if isinstance(info, dict) else info
            raise InvalidInputError(f"{info_path}: expected format {STORE_FORMAT!r}, got {found!r}")
        if not isinstance(info.get("version"), int) or info["version"] > STORE_VERSION:
            raise InvalidInputError(
                f"{info_path}: store version {info.get('version')!r} is not supported "
                f"(this patchalign reads <= {STORE_VERSION})"
            )
        (root / EPISODES_DIR).mkdir(exist_ok=True)
        return cls(root, info, on_corrupt)

    def refresh(self) -> None:
        """Rescan the episodes folder (e.g. after another process wrote to it)."""
        handles: list[_EpisodeHandle] = []
        skipped: list[SkippedEpisode] = []
        numbers = []
        for number, folder in _list_episode_folders(self.path / EPISODES_DIR):
            numbers.append(number)
            try:
                meta = _read_episode_meta(folder, len(handles))
            except CorruptEpisodeError as err:
                if self._on_corrupt == "raise":
                    raise
                logger.warning("skipping %s", err)
                skipped.append(SkippedEpisode(folder, str(err)))
                continue
            handles.append(_EpisodeHandle(meta))
        self._handles, self.skipped = handles, skipped
        self._next_number = max(numbers, default=-1) + 1

    # ---------------------------------------------------------------- reading
    @property
    def metadata(self) -> dict[str, Any]:
        """The free metadata of ``store.json``."""
        return self._info.get("metadata", {})

    @property
    def tasks(self) -> list[str]:
        """Sorted distinct task names."""
        return sorted({h.meta.task for h in self._handles})

    def __len__(self) -> int:
        return len(self._handles)

    def __getitem__(self, index: int) -> Episode:
        """Load episode ``index`` completely (pcd computed from depth if not stored)."""
        handle = self._handle(index)
        meta = handle.meta
        everything = (np.arange(meta.num_frames), np.arange(len(meta.cameras)))
        arrays = {
            name: handle.read_frames(name, *everything) if _SCHEMA[name][1] else handle.read(name)
            for name in meta.arrays
        }
        keyframes = None if meta.keyframes is None else np.asarray(meta.keyframes, dtype=np.int64)
        ep = Episode(
            rgb=arrays["rgb"],
            pcd=arrays.get("pcd"),
            proprio=arrays["proprio"],
            action=arrays["action"],
            instruction=meta.instruction,
            task=meta.task,
            cameras=list(meta.cameras),
            seed=meta.seed,
            keyframes=keyframes,
            intrinsics=arrays.get("intrinsics"),
            extrinsics=arrays.get("extrinsics"),
            depth=arrays.get("depth"),
            env_action=arrays.get("env_action"),
            meta=dict(meta.meta),
        )
        try:
            ep.validate()
        except ValueError as err:
            raise _corrupt(meta.path, str(err)) from err
        return ep.ensure_pcd()

    def __iter__(self) -> Iterator[Episode]:
        for i in range(len(self)):
            yield self[i]

    def episode_meta(self, index: int) -> EpisodeMeta:
        """Metadata of episode ``index`` (no array is read)."""
        return self._handle(index).meta

    def episode_path(self, index: int) -> Path:
        """The zarr group folder of episode ``index``."""
        return self._handle(index).meta.path

    def low_dim(self, index: int) -> dict[str, np.ndarray]:
        """Small arrays of episode ``index``, cached after the first read.

        Returns:
            dict with ``proprio`` (T, 8), ``action`` (T, 8) and, when stored,
            ``intrinsics`` (ncam, 3, 3) and ``extrinsics`` (T, ncam, 4, 4).
            Treat them as read-only: they are shared between calls.
        """
        return self._handle(index).low_dim()

    def load_frames(
        self, index: int, frames: Sequence[int], cameras: Sequence[int | str] | None = None
    ) -> dict[str, np.ndarray]:
        """Read the images of some frames of one episode, and nothing else.

        Args:
            index: the episode.
            frames: F frame indices (any order, repeats allowed).
            cameras: camera names or indices to read (in that order);
                ``None`` = all cameras.

        Returns:
            ``rgb`` (F, c, 3, H, W) uint8 and ``pcd`` (F, c, 3, H, W) float32
            (back-projected from depth when the episode stores no pcd).
        """
        handle = self._handle(index)
        meta = handle.meta
        frame_ids = _check_frames(frames, meta)
        cam_ids = _camera_indices(cameras, meta)
        # Read each distinct frame once, then expand: zarr orthogonal indexing
        # wants sorted unique selections to read every chunk once.
        unique, inverse = np.unique(frame_ids, return_inverse=True)
        cams_sorted, cam_inverse = np.unique(cam_ids, return_inverse=True)

        def read(name: str) -> np.ndarray:
            block = handle.read_frames(name, unique, cams_sorted)
            if len(unique) == len(frame_ids) and np.array_equal(cams_sorted, cam_ids):
                return block if np.array_equal(unique, frame_ids) else block[inverse]
            return block[inverse][:, cam_inverse]

        rgb = read("rgb")
        if "pcd" in meta.arrays:
            pcd = read("pcd")
        else:
            low = handle.low_dim()
            depth = read("depth")
            pcd = pcd_from_depth(depth, low["intrinsics"][cam_ids], low["extrinsics"][frame_ids][:, cam_ids])
        return {"rgb": rgb, "pcd": pcd}

    def find(self, **criteria: Any) -> list[int]:
        """Indices of the episodes whose metadata equals every criterion.

        Keys are :class:`EpisodeMeta` fields (``task=``, ``seed=``,
        ``instruction=``...). Unknown keys raise ``ValueError``.
        """
        known = set(EpisodeMeta.__dataclass_fields__)
        unknown = set(criteria) - known
        if unknown:
            raise ValueError(f"find(): unknown keys {sorted(unknown)}; known: {sorted(known)}")
        return [h.meta.index for h in self._handles if all(getattr(h.meta, k) == v for k, v in criteria.items())]

    def lookup(self, *, task: str, seed: int) -> int | None:
        """The index of the episode with this (task, seed), or ``None``.

        Resumable collection uses this to skip demos already collected.
        """
        found = self.find(task=task, seed=seed)
        return found[0] if found else None

    def has_episode_with(self, task: str, seed: int) -> bool:
        """Whether an episode with this (task, seed) is stored."""
        return self.lookup(task=task, seed=seed) is not None

    # ---------------------------------------------------------------- writing
    def write_episode(self, episode: Episode) -> int:
        """Validate and atomically write one episode; return its index.

        Raises:
            ValueError: the episode breaks the contract (field named).
        """
        episode.validate()
        episodes_dir = self.path / EPISODES_DIR
        _clean_stale_temps(episodes_dir)
        temp = episodes_dir / f"{TEMP_PREFIX}{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        try:
            attrs = _write_episode_group(temp, episode)
            final = self._rename_into_place(temp)
        except BaseException:
            shutil.rmtree(temp, ignore_errors=True)
            raise
        meta = _meta_from_attrs(attrs, final, len(self._handles))
        self._handles.append(_EpisodeHandle(meta))
        return meta.index

    def update_metadata(self, **entries: Any) -> None:
        """Merge entries into the free metadata of ``store.json`` (atomic rewrite)."""
        info = dict(self._info)
        info["metadata"] = {**self.metadata, **entries}
        _check_json(info["metadata"], "store metadata")
        _write_json_atomic(self.path / STORE_FILE, info)
        self._info = info

    def _rename_into_place(self, temp: Path) -> Path:
        # Another process may take the same number between our scan and the
        # rename; rename() then fails on the non-empty target and we move on.
        for _ in range(1000):
            final = self.path / EPISODES_DIR / f"ep_{self._next_number:06d}"
            self._next_number += 1
            if final.exists():
                continue
            try:
                os.rename(temp, final)
                return final
            except OSError as err:
                if err.errno not in (errno.EEXIST, errno.ENOTEMPTY):
                    raise
        raise RuntimeError(f"could not find a free episode name in {self.path / EPISODES_DIR}")

    def _handle(self, index: int) -> _EpisodeHandle:
        if isinstance(index, (bool, np.bool_)) or not isinstance(index, (int, np.integer)):
            raise TypeError(f"episode index must be an int, got {type(index).__name__}")
        if not -len(self._handles) <= index < len(self._handles):
            raise IndexError(f"episode index {index} out of range for a store of {len(self._handles)} episodes")
        return self._handles[index]

    def __repr__(self) -> str:
        return (
            f"EpisodeStore({str(self.path)!r}, episodes={len(self)}, "
            f"tasks={len(self.tasks)}, skipped={len(self.skipped)})"
        )


# ------------------------------------------------------------------ writing
def _write_episode_group(folder: Path, ep: Episode) -> dict[str, Any]:
    """Write ``ep`` as a zarr group at ``folder``; return the group attributes."""
    arrays = {
        name: getattr(ep, name)
        for name in ("rgb", "pcd", "depth", "proprio", "action", "intrinsics", "extrinsics", "env_action")
        if getattr(ep, name) is not None
    }
    attrs = {
        "patchalign_episode": STORE_VERSION,
        "task": ep.task,
        "instruction": ep.instruction,
        "seed": int(ep.seed),
        "cameras": list(ep.cameras),
        "num_frames": ep.num_frames,
        "image_size": list(ep.image_size),
        "keyframes": None if ep.keyframes is None else [int(k) for k in ep.keyframes],
        "arrays": {name: {"shape": list(a.shape), "dtype": a.dtype.name} for name, a in arrays.items()},
        "meta": ep.meta,
    }
    # Attributes at creation: one metadata write instead of one per key.
    group = zarr.create_group(str(folder), attributes=attrs, overwrite=False)
    for name, data in arrays.items():
        data = np.ascontiguousarray(data)
        per_frame = _SCHEMA[name][1]
        chunks = (1, 1, *data.shape[2:]) if per_frame else data.shape
        array = group.create_array(
            name,
            shape=data.shape,
            dtype=data.dtype,
            chunks=chunks,
            compressors=_compressor(data.dtype),
            chunk_key_encoding=_CHUNK_KEY_ENCODING,
            config=_ARRAY_CONFIG,
        )
        array[...] = data
    return attrs


def _write_json_atomic(path: Path, obj: Any) -> None:
    temp = path.with_name(f"{TEMP_PREFIX}{path.name}-{uuid.uuid4().hex[:8]}")
    try:
        temp.write_text(json.dumps(obj, indent=2, allow_nan=False))
        os.replace(temp, path)
    except BaseException:
        temp.unlink(missing_ok=True)
        raise


def _check_json(obj: Any, what: str) -> None:
    try:
        json.dumps(obj, allow_nan=False)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{what} must be JSON-serialisable: {err}") from err


def _clean_stale_temps(episodes_dir: Path) -> None:
    """Remove temp folders left by crashed writers of this host.

    A temp folder is named ``.tmp-<host>-<pid>-<hex>``; it is stale when its
    process no longer runs. Folders of other hosts (a shared file system) and
    of live writers are left alone.
    """
    host = socket.gethostname()
    for entry in episodes_dir.iterdir():
        if not entry.name.startswith(TEMP_PREFIX) or not entry.is_dir():
            continue
        match = re.match(rf"^{re.escape(TEMP_PREFIX)}(.+)-(\d+)-[0-9a-f]{{8}}$", entry.name)
        if match is not None and (match.group(1) != host or _pid_alive(int(match.group(2)))):
            continue
        logger.info("removing stale temp episode folder %s", entry)
        shutil.rmtree(entry, ignore_errors=True)


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        # Our own writes clean up after themselves; a folder of ours is only
        # left by a write that was interrupted, so it is stale.
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


# ------------------------------------------------------------------ reading
def _list_episode_folders(episodes_dir: Path) -> list[tuple[int, Path]]:
    found = []
    for entry in episodes_dir.iterdir():
        match = _EPISODE_RE.match(entry.name)
        if match is not None and entry.is_dir():
            found.append((int(match.group(1)), entry))
    return sorted(found)


def _read_json(path: Path, folder: Path, what: str) -> dict[str, Any]:
    try:
        obj = json.loads(path.read_text())
    except FileNotFoundError:
        raise _corrupt(folder, f"{what} is missing ({path.name} not found)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise _corrupt(folder, f"{what} is unreadable ({path}: {err})") from None
    if not isinstance(obj, dict):
        raise _corrupt(folder, f"{what} is not a JSON object ({path})")
    return obj


def _read_episode_meta(folder: Path, index: int) -> EpisodeMeta:
    """Check one episode folder's metadata and array headers (no bulk data)."""
    group = _read_json(folder / "zarr.json", folder, "the group metadata")
    if group.get("node_type") != "group" or group.get("zarr_format") != 3:
        raise _corrupt(folder, "zarr.json is not a zarr v3 group")
    attrs = group.get("attributes")
    if not isinstance(attrs, dict):
        raise _corrupt(folder, "group attributes are missing")
    for key, kind in _REQUIRED_ATTRS.items():
        if key not in attrs:
            raise _corrupt(folder, f"attribute '{key}' is missing")
        if not isinstance(attrs[key], kind) or isinstance(attrs[key], bool):
            raise _corrupt(folder, f"attribute '{key}' should be {kind.__name__}, got {attrs[key]!r}")
    meta = _meta_from_attrs(attrs, folder, index)
    _check_array_headers(folder, attrs, meta)
    return meta


def _meta_from_attrs(attrs: dict[str, Any], folder: Path, index: int) -> EpisodeMeta:
    try:
        keyframes = attrs.get("keyframes")
        return EpisodeMeta(
            index=index,
            name=folder.name,
            path=folder,
            task=attrs["task"],
            instruction=attrs["instruction"],
            seed=int(attrs["seed"]),
            num_frames=int(attrs["num_frames"]),
            cameras=tuple(attrs["cameras"]),
            image_size=(int(attrs["image_size"][0]), int(attrs["image_size"][1])),
            keyframes=None if keyframes is None else tuple(int(k) for k in keyframes),
            arrays={name: tuple(int(d) for d in spec["shape"]) for name, spec in attrs["arrays"].items()},
            dtypes={name: str(spec["dtype"]) for name, spec in attrs["arrays"].items()},
            meta=attrs["meta"],
        )
    except (KeyError, TypeError, ValueError, IndexError) as err:
        raise _corrupt(folder, f"malformed attributes ({type(err).__name__}: {err})") from None


def _check_array_headers(folder: Path, attrs: dict[str, Any], meta: EpisodeMeta) -> None:
    """Every declared array exists with the shape/dtype the attributes imply."""
    names = set(meta.arrays)
    missing = [n for n in _REQUIRED_ARRAYS if n not in names]
    if "pcd" not in names and not {"depth", "intrinsics", "extrinsics"} <= names:
        missing.append("pcd (or depth + intrinsics + extrinsics)")
    if missing:
        raise _corrupt(folder, f"arrays {missing} are not declared in its attributes")
    unknown = names - set(_SCHEMA)
    if unknown:
        raise _corrupt(folder, f"unknown arrays {sorted(unknown)}")
    h, w = meta.image_size
    sizes = {"T": meta.num_frames, "ncam": len(meta.cameras), "H": h, "W": w}
    if "env_action" in meta.arrays and len(meta.arrays["env_action"]) == 2:
        sizes["A"] = meta.arrays["env_action"][1]
    kf = meta.keyframes
    if kf is not None and (any(k < 0 or k >= meta.num_frames for k in kf) or list(kf) != sorted(set(kf))):
        raise _corrupt(folder, f"keyframes {list(kf)} are not sorted indices in [0, {meta.num_frames})")
    for name in sorted(names):
        dims, per_frame, dtype_rule = _SCHEMA[name]
        expected = tuple(sizes[d] if isinstance(d, str) else d for d in dims)
        header = _read_json(folder / name / "zarr.json", folder, f"array '{name}'")
        shape = tuple(header.get("shape", ()))
        if header.get("node_type") != "array" or shape != expected or meta.arrays[name] != expected:
            raise _corrupt(
                folder, f"array '{name}' should have shape {expected}, "
                f"found {shape} on disk and {meta.arrays[name]} in the attributes"
            )
        dtype = str(header.get("data_type"))
        if dtype != attrs["arrays"][name].get("dtype") or not _dtype_ok(dtype, dtype_rule):
            raise _corrupt(folder, f"array '{name}' has dtype {dtype}, expected {dtype_rule}")
        if header.get("chunk_key_encoding", {}).get("configuration", {}).get("separator") != ".":
            raise _corrupt(folder, f"array '{name}' uses an unexpected chunk layout")
        # The first and last chunk: catches truncated copies cheaply; the
        # per-read check covers the rest.
        last = (shape[0] - 1, shape[1] - 1) if per_frame else None
        for coord in ([(0,) * len(shape)] if last is None else [(0,) * len(shape), (*last, *(0,) * (len(shape) - 2))]):
            chunk = folder / name / ("c." + ".".join(str(i) for i in coord))
            if not chunk.is_file():
                raise _corrupt(folder, f"array '{name}' is missing chunk {chunk.name}")


_NUMERIC_DTYPES = {
    "bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64", "float16", "float32", "float64",
}


def _dtype_ok(dtype: str, rule: str) -> bool:
    if rule == "any":
        return dtype in _NUMERIC_DTYPES
    if rule == "float":
        return dtype in {"float16", "float32", "float64"}
    return dtype == rule


def _check_frames(frames: Sequence[int], meta: EpisodeMeta) -> np.ndarray:
    ids = np.asarray(frames, dtype=np.int64).reshape(-1)
    if ids.size == 0:
        raise ValueError("load_frames: frames is empty")
    if ids.min() < 0 or ids.max() >= meta.num_frames:
        raise IndexError(
            f"load_frames: frames {ids.tolist()} out of range for {meta.name} with {meta.num_frames} frames"
        )
    return ids


def _camera_indices(cameras: Sequence[int | str] | None, meta: EpisodeMeta) -> np.ndarray:
    if cameras is None:
        return np.arange(len(meta.cameras))
    ids = []
    for cam in cameras:
        if isinstance(cam, str):
            if cam not in meta.cameras:
                raise ValueError(f"camera {cam!r} not in episode {meta.name}; available: {list(meta.cameras)}")
            ids.append(meta.cameras.index(cam))
        elif isinstance(cam, (int, np.integer)) and 0 <= cam < len(meta.cameras):
            ids.append(int(cam))
        else:
            raise ValueError(f"camera {cam!r} is not a name or index of {list(meta.cameras)}")
    if not ids:
        raise ValueError("cameras is empty")
    return np.asarray(ids, dtype=np.int64)
