"""Training samples from an episode store: the canonical sample of the policy.

This is the "dataset" half of the replay-buffer / dataset split: an
:class:`EpisodeDataset` turns (episode, frame) pairs of an
:class:`~patchalign.data.store.EpisodeStore` into the sample dict of
``docs/contracts.md`` (rgb, pcd, instruction, gripper_history, action, task),
reading only the frame it needs. It implements the two prediction modes of the
method spec (section 5):

* keypose (RLBench, 3DDA): the input is a decision frame (the first frame and
  every keyframe), the target is the next keyframe's pose, L = 1;
* trajectory (CALVIN, 3DDA): the target is the next L poses, or (3DDA's
  CALVIN recipe) the path to the next keyframe resampled to L points.

:class:`EpochSampler` is the index order for training: a per-epoch
permutation derived from (seed, epoch) only, sharded across DDP ranks, with a
state (epoch, position) that a checkpoint stores so that a resumed run sees
exactly the sample sequence it would have seen without the interruption.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset, Sampler

from patchalign.data.episode import REGION_FLOOR_KEY
from patchalign.data.store import EpisodeMeta, EpisodeStore

Mode = Literal["keypose", "trajectory"]
TrajectoryTarget = Literal["measured", "commanded"]
TRAJECTORY_TARGETS: tuple[str, ...] = ("measured", "commanded")


@dataclass
class SamplerConfig:
    """How samples are cut from episodes.

    Attributes:
        mode: ``"keypose"`` (target = next keyframe pose, horizon 1) or
            ``"trajectory"`` (target = the next ``horizon`` poses).
        horizon: L, the number of target poses (must be 1 in keypose mode;
            3DDA CALVIN: 20).
        nhist: number of gripper states in ``gripper_history`` (3DDA: 3).
        cameras: camera names to keep, in this order; ``None`` keeps every
            camera in stored order.
        image_size: resize images to this size (int = square, or (H, W));
            RGB bilinearly, the point cloud by nearest neighbour so that no
            pixel mixes the xyz of two surfaces. ``None`` keeps the stored size.
        trajectory_to_keyframe: trajectory mode only: the target is the path
            from the current frame to the next keyframe, resampled to
            ``horizon + 1`` points (xyz linear, quaternion slerp) with the
            first (the current pose) dropped.
        frame_stride: trajectory mode only: use every n-th frame as an input.
        trajectory_target: trajectory mode only: ``"measured"`` (the next
            ``horizon`` measured states, ``proprio[t+1 .. t+L]``) or
            ``"commanded"`` (the store's action rows ``action[t .. t+L-1]``:
            what the robot was told to reach after each step, e.g. a Meta-World
            store collected with ``action_target="commanded"``: the TCP setpoint
            and the binary gripper command). On a robot whose measured pose lags
            its command (Meta-World's hand trails its mocap setpoint by
            centimetres) only the commanded target reproduces the demonstration
            when executed through a position controller.
    """

    # --- what is predicted
    mode: Mode = "keypose"
    horizon: int = 1
    nhist: int = 3
    trajectory_to_keyframe: bool = False
    # --- which inputs
    cameras: tuple[str, ...] | None = None
    image_size: int | tuple[int, int] | None = None
    frame_stride: int = 1
    trajectory_target: TrajectoryTarget = "measured"

    def __post_init__(self) -> None:
        if self.mode not in ("keypose", "trajectory"):
            raise ValueError(f"SamplerConfig.mode must be 'keypose' or 'trajectory', got {self.mode!r}")
        if not isinstance(self.horizon, int) or self.horizon < 1:
            raise ValueError(f"SamplerConfig.horizon must be an int >= 1, got {self.horizon!r}")
        if self.mode == "keypose" and self.horizon != 1:
            raise ValueError(f"SamplerConfig.horizon must be 1 in keypose mode (one next keypose), got {self.horizon}")
        if not isinstance(self.nhist, int) or self.nhist < 1:
            raise ValueError(f"SamplerConfig.nhist must be an int >= 1, got {self.nhist!r}")
        if self.trajectory_to_keyframe and self.mode != "trajectory":
            raise ValueError("SamplerConfig.trajectory_to_keyframe needs mode='trajectory'")
        if not isinstance(self.frame_stride, int) or self.frame_stride < 1:
            raise ValueError(f"SamplerConfig.frame_stride must be an int >= 1, got {self.frame_stride!r}")
        if self.trajectory_target not in TRAJECTORY_TARGETS:
            raise ValueError(
                f"SamplerConfig.trajectory_target must be one of {TRAJECTORY_TARGETS}, got {self.trajectory_target!r}"
            )
        if self.trajectory_target != "measured" and (self.mode != "trajectory" or self.trajectory_to_keyframe):
            raise ValueError(
                "SamplerConfig.trajectory_target='commanded' needs mode='trajectory' without trajectory_to_keyframe"
            )
        if self.mode == "keypose" and self.frame_stride != 1:
            raise ValueError(
                "SamplerConfig.frame_stride applies to trajectory mode only (keypose samples are the keyframes)"
            )
        if self.cameras is not None:
            if isinstance(self.cameras, str):
                raise ValueError(f"SamplerConfig.cameras must be a list of names, got the string {self.cameras!r}")
            self.cameras = tuple(self.cameras)
            if not self.cameras or len(set(self.cameras)) != len(self.cameras):
                raise ValueError(f"SamplerConfig.cameras must be distinct names, got {self.cameras}")
        if self.image_size is not None:
            size = (self.image_size, self.image_size) if isinstance(self.image_size, int) else tuple(self.image_size)
            if len(size) != 2 or not all(isinstance(s, int) and s >= 1 for s in size):
                raise ValueError(
                    f"SamplerConfig.image_size must be None, an int or (H, W) of positive ints, got {self.image_size!r}"
                )
            self.image_size = size if size[0] != size[1] else size[0]

    @property
    def output_size(self) -> tuple[int, int] | None:
        """(H, W) of resized images, or ``None`` when not resizing."""
        if self.image_size is None:
            return None
        return (self.image_size, self.image_size) if isinstance(self.image_size, int) else tuple(self.image_size)


class EpisodeDataset(Dataset):
    """Index-based dataset of (episode, frame) samples of a store.

    The index is a plain list built from episode metadata only, so the dataset
    works with any index sampler (``EpochSampler``, ``DistributedSampler``)
    and is deterministic: sample ``i`` is always the same (episode, frame).

    Args:
        store: the episode store.
        config: how samples are cut.
        episodes: store indices to use (e.g. from :func:`split_episodes`);
            ``None`` = all.
    """

    def __init__(self, store: EpisodeStore, config: SamplerConfig, episodes: Sequence[int] | None = None) -> None:
        self.store = store
        self.config = config
        self.episodes = list(range(len(store))) if episodes is None else [int(e) for e in episodes]
        self._cameras: dict[int, np.ndarray] = {}
        rows: list[tuple[int, int, int]] = []
        for ep in self.episodes:
            meta = store.episode_meta(ep)
            recorded = (meta.meta or {}).get("action_target")
            if config.trajectory_target == "commanded" and recorded not in (None, "commanded"):
                raise ValueError(
                    f"episode {meta.name} stores action_target={recorded!r}, not the commanded poses that "
                    "trajectory_target='commanded' trains on; collect with --action-target commanded"
                )
            self._cameras[ep] = _select_cameras(meta, config.cameras)
            rows.extend((ep, t, target) for t, target in _sample_frames(meta, config))
        self._check_batchable()
        # (N, 3) int64: episode, input frame, keypose target index (action row).
        self._index = np.asarray(rows, dtype=np.int64).reshape(-1, 3)

    def __len__(self) -> int:
        return int(self._index.shape[0])

    def sample_location(self, index: int) -> tuple[int, int]:
        """(episode, frame) of sample ``index``."""
        ep, t, _ = self._index[index]
        return int(ep), int(t)

    def __getitem__(self, index: int) -> dict[str, Any]:
        """The canonical sample (contracts.md) plus ``episode`` and ``frame``.

        Returns:
            ``rgb`` (ncam, 3, H, W) float32 in [0, 1], ``pcd`` (ncam, 3, H, W)
            float32 (NaN invalid), ``gripper_history`` (nhist, 8), ``action``
            (L, 8), ``instruction`` and ``task`` str, ``region_floor`` () float32
            (the episode's recorded support height, NaN if none),
            ``episode``/``frame`` int.
        """
        if not -len(self) <= index < len(self):
            raise IndexError(f"sample {index} out of range for {len(self)} samples")
        ep, t, target = (int(v) for v in self._index[index])
        meta = self.store.episode_meta(ep)
        images = self.store.load_frames(ep, [t], self._cameras[ep])
        # numpy for the conversion: single-threaded and predictable, where a
        # torch op on a busy machine waits for its intra-op thread pool.
        rgb = torch.from_numpy(np.multiply(images["rgb"][0], np.float32(1.0 / 255.0), dtype=np.float32))
        pcd = torch.from_numpy(images["pcd"][0])
        if self.config.output_size is not None:
            rgb, pcd = resize_images(rgb, pcd, self.config.output_size)
        low = self.store.low_dim(ep)
        proprio = low["proprio"]
        return {
            "rgb": rgb,
            "pcd": pcd,
            "instruction": meta.instruction,
            "gripper_history": torch.from_numpy(history_window(proprio, t, self.config.nhist)),
            "action": torch.from_numpy(self._target(meta, low, t, target)),
            "task": meta.task,
            "region_floor": torch.tensor(region_floor_of(meta), dtype=torch.float32),
            "episode": ep,
            "frame": t,
        }

    def _target(self, meta: EpisodeMeta, low: dict[str, np.ndarray], t: int, target: int) -> np.ndarray:
        cfg = self.config
        if cfg.mode == "keypose":
            return low["action"][target][None].copy()
        return trajectory_mode_target(low, meta.keyframes, t, cfg)

    def _check_batchable(self) -> None:
        # Samples of different camera counts or image sizes cannot be stacked
        # into one batch: say so now rather than in the collate of step 1000.
        shapes = set()
        for ep in self.episodes:
            size = self.config.output_size or self.store.episode_meta(ep).image_size
            shapes.add((len(self._cameras[ep]), *size))
        if len(shapes) > 1:
            raise ValueError(
                f"episodes give samples of different (ncam, H, W): {sorted(shapes)}; "
                "select the same cameras (SamplerConfig.cameras) and/or set SamplerConfig.image_size"
            )


def region_floor_of(meta: EpisodeMeta) -> float:
    """The episode's recorded support height (m), or NaN when the store records none."""
    value = (meta.meta or {}).get(REGION_FLOOR_KEY)
    return float("nan") if value is None else float(value)


# ------------------------------------------------------------ target rules
def _sample_frames(meta: EpisodeMeta, cfg: SamplerConfig) -> list[tuple[int, int]]:
    """(input frame, keypose action row) pairs of one episode."""
    t_count = meta.num_frames
    if cfg.mode == "trajectory":
        # The last frame has no future to predict.
        return [(t, -1) for t in range(0, t_count - 1, cfg.frame_stride)]
    keyframes = meta.keyframes
    if keyframes is None or list(keyframes) == list(range(t_count)):
        # Keyframe-only store: every frame is a decision, action[t] is already
        # the next keyframe's pose.
        return [(t, t) for t in range(t_count)]
    # Dense store: decide at the first frame and at every keyframe; the target
    # is the pose commanded just before the next keyframe, i.e. (dense
    # action = next frame's pose) the pose at that keyframe.
    decisions = sorted({0, *keyframes})
    pairs = []
    for t in decisions:
        later = [k for k in keyframes if k > t]
        if later:
            pairs.append((t, later[0] - 1))
    return pairs


def trajectory_mode_target(low: dict[str, np.ndarray], keyframes: Sequence[int] | None, t: int,
                           config: SamplerConfig) -> np.ndarray:
    """The trajectory-mode target of frame ``t`` of an episode (the rule the trainer and the
    closed-loop ceilings share).

    Args:
        low: ``proprio (T, 8)`` and ``action (T, 8)`` of the episode.
        keyframes: its keyframes (``None``: every frame).
        t: the current frame.
        config: ``horizon``, ``trajectory_to_keyframe`` and ``trajectory_target`` are read.

    Returns:
        ``(L, 8)`` float32: with ``trajectory_to_keyframe`` the path from frame t to the next
        keyframe resampled to L points (:func:`resample_path`), else :func:`trajectory_target`.
    """
    if config.trajectory_to_keyframe:
        end = _next_keyframe(keyframes, low["proprio"].shape[0], t)
        return resample_path(low["proprio"][t : end + 1], config.horizon)
    return trajectory_target(low, t, config.horizon, config.trajectory_target)


def _next_keyframe(keyframes: Sequence[int] | None, num_frames: int, t: int) -> int:
    """The first keyframe after t (every frame when keyframes is None), else the last frame."""
    if keyframes is None:
        return min(t + 1, num_frames - 1)
    later = [k for k in keyframes if k > t]
    return int(later[0]) if later else num_frames - 1


def history_window(proprio: np.ndarray, t: int, nhist: int) -> np.ndarray:
    """The last ``nhist`` states up to frame t, oldest first.

    Args:
        proprio: ``(T, 8)`` states.
        t: current frame.
        nhist: window length.

    Returns:
        ``(nhist, 8)`` float32 = proprio[t-nhist+1 .. t], frames before 0
        replaced by frame 0.
    """
    idx = np.clip(np.arange(t - nhist + 1, t + 1), 0, None)
    return proprio[idx].astype(np.float32, copy=True)


def trajectory_target(low: dict[str, np.ndarray], t: int, horizon: int, rule: str) -> np.ndarray:
    """The trajectory-mode target of frame ``t`` (the one rule the trainer and the closed-loop
    ceiling share).

    Args:
        low: an episode's low-dim arrays: ``proprio (T, 8)`` and ``action (T, 8)``, where
            ``action[i]`` is the pose commanded by the step taken at frame ``i``.
        t: current frame.
        horizon: L.
        rule: ``"measured"`` or ``"commanded"`` (:class:`SamplerConfig`).

    Returns:
        ``(L, 8)`` float32: ``proprio[t+1 .. t+L]`` or ``action[t .. t+L-1]``, indices past the
        end replaced by the last row.
    """
    if rule == "measured":
        return future_window(low["proprio"], t, horizon)
    if rule == "commanded":
        action = low["action"]
        idx = np.clip(np.arange(t, t + horizon), None, action.shape[0] - 1)
        return action[idx].astype(np.float32, copy=True)
    raise ValueError(f"unknown trajectory target {rule!r}; expected one of {TRAJECTORY_TARGETS}")


def future_window(proprio: np.ndarray, t: int, horizon: int) -> np.ndarray:
    """The next ``horizon`` states after frame t, padded with the final state.

    Returns:
        ``(horizon, 8)`` float32 = proprio[t+1 .. t+horizon], indices past
        the end replaced by the last frame.
    """
    idx = np.clip(np.arange(t + 1, t + 1 + horizon), None, proprio.shape[0] - 1)
    return proprio[idx].astype(np.float32, copy=True)


def resample_path(path: np.ndarray, horizon: int) -> np.ndarray:
    """Resample a pose path to ``horizon + 1`` evenly timed points, drop the first.

    Positions are interpolated linearly, quaternions (xyzw) by slerp, and the
    gripper openness is taken from the nearest original frame (it is a
    binary command; blending it would invent half-open states).

    Args:
        path: ``(n, 8)`` poses from the current frame (first) to the target
            keyframe (last), n >= 1.
        horizon: L.

    Returns:
        ``(L, 8)`` float32; the last row equals ``path[-1]``.
    """
    n = path.shape[0]
    if n == 1:
        return np.repeat(path.astype(np.float32), horizon, axis=0)
    times = np.linspace(0.0, n - 1, horizon + 1)[1:]
    lo = np.minimum(np.floor(times).astype(np.int64), n - 2)
    frac = times - lo
    p0, p1 = path[lo].astype(np.float64), path[lo + 1].astype(np.float64)
    out = np.empty((horizon, 8), dtype=np.float64)
    out[:, :3] = p0[:, :3] + frac[:, None] * (p1[:, :3] - p0[:, :3])
    out[:, 3:7] = slerp(p0[:, 3:7], p1[:, 3:7], frac)
    out[:, 7] = path[np.floor(times + 0.5).astype(np.int64), 7]
    # Exact endpoint: the target keyframe, not a float re-computation of it.
    out[-1] = path[-1]
    return out.astype(np.float32)


def slerp(q0: np.ndarray, q1: np.ndarray, frac: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions along the short arc.

    Args:
        q0, q1: ``(N, 4)`` unit quaternions (any fixed component order).
        frac: ``(N,)`` interpolation fractions in [0, 1].

    Returns:
        ``(N, 4)`` unit quaternions.
    """
    dot = np.sum(q0 * q1, axis=-1)
    # q and -q are the same rotation: take the short way round.
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    near = sin_theta < 1e-6
    safe = np.where(near, 1.0, sin_theta)
    w0 = np.where(near, 1.0 - frac, np.sin((1.0 - frac) * theta) / safe)
    w1 = np.where(near, frac, np.sin(frac * theta) / safe)
    q = w0[:, None] * q0 + w1[:, None] * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _select_cameras(meta: EpisodeMeta, cameras: tuple[str, ...] | None) -> np.ndarray:
    if cameras is None:
        return np.arange(len(meta.cameras))
    unknown = [c for c in cameras if c not in meta.cameras]
    if unknown:
        raise ValueError(f"cameras {unknown} not in episode {meta.name} ({meta.path}); available: {list(meta.cameras)}")
    return np.asarray([meta.cameras.index(c) for c in cameras], dtype=np.int64)


def resize_images(rgb: torch.Tensor, pcd: torch.Tensor, size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Resize RGB bilinearly and the xyz image by nearest neighbour.

    Both use pixel-centre alignment, so a pixel's colour and xyz stay paired.

    Args:
        rgb: ``(..., 3, H, W)`` float images.
        pcd: ``(..., 3, H, W)`` world xyz, NaN = invalid.
        size: (H', W').

    Returns:
        ``(..., 3, H', W')`` rgb and pcd.
    """
    if tuple(rgb.shape[-2:]) == tuple(size):
        return rgb, pcd
    lead = rgb.shape[:-3]
    flat_rgb = rgb.reshape(-1, *rgb.shape[-3:])
    flat_pcd = pcd.reshape(-1, *pcd.shape[-3:])
    downscale = size[0] < rgb.shape[-2] or size[1] < rgb.shape[-1]
    out_rgb = F.interpolate(flat_rgb, size=size, mode="bilinear", align_corners=False, antialias=downscale)
    out_pcd = F.interpolate(flat_pcd, size=size, mode="nearest-exact")
    return out_rgb.clamp_(0.0, 1.0).reshape(*lead, 3, *size), out_pcd.reshape(*lead, 3, *size)


# ------------------------------------------------------------------ batching
def collate_samples(samples: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Stack samples into a batch: tensors stacked, strings kept as lists.

    Args:
        samples: B sample dicts with the same keys.

    Returns:
        The batch: tensors ``(B, ...)``, ints as an int64 tensor ``(B,)``,
        strings (and anything else) as lists of length B.
    """
    if not samples:
        raise ValueError("collate_samples: no samples")
    keys = list(samples[0])
    for i, sample in enumerate(samples):
        if set(sample) != set(keys):
            raise ValueError(f"collate_samples: sample {i} has keys {sorted(sample)}, expected {sorted(keys)}")
    batch: dict[str, Any] = {}
    for key in keys:
        values = [s[key] for s in samples]
        if isinstance(values[0], torch.Tensor):
            shapes = {tuple(v.shape) for v in values}
            if len(shapes) > 1:
                raise ValueError(f"collate_samples: '{key}' has different shapes {sorted(shapes)}")
            batch[key] = torch.stack(values)
        elif all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in values):
            batch[key] = torch.tensor(values, dtype=torch.int64)
        else:
            batch[key] = values
    return batch


# ------------------------------------------------------------------ splitting
def split_episodes(store: EpisodeStore, val_fraction: float, seed: int = 0) -> tuple[list[int], list[int]]:
    """Split episode indices into train / validation, task by task.

    Each task gives ``round(n * val_fraction)`` episodes to validation but
    always keeps at least one for training. Deterministic in ``seed``, and a
    task's split does not depend on which other tasks are in the store.

    Returns:
        (train_ids, val_ids), each sorted.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    by_task: dict[str, list[int]] = {}
    for i in range(len(store)):
        by_task.setdefault(store.episode_meta(i).task, []).append(i)
    train: list[int] = []
    val: list[int] = []
    for task, ids in by_task.items():
        # crc32, not hash(): Python salts str hashes per process.
        rng = np.random.default_rng([seed, zlib.crc32(task.encode())])
        order = rng.permutation(len(ids))
        n_val = min(int(round(len(ids) * val_fraction)), len(ids) - 1)
        val.extend(ids[j] for j in order[:n_val])
        train.extend(ids[j] for j in order[n_val:])
    return sorted(train), sorted(val)


# ------------------------------------------------------------------ sampling
class EpochSampler(Sampler[int]):
    """Endless, resumable, DDP-sharded sample order.

    Epoch e is the permutation of ``range(n)`` drawn from ``(seed, e)`` only,
    so the sequence does not depend on how often the run was interrupted.
    Each of ``world_size`` ranks takes the strided slice ``rank::world_size``
    of it: disjoint and of equal length. With ``drop_last`` the tail that does
    not divide evenly is dropped; otherwise the permutation is padded with
    its own start (a few samples are then seen twice per epoch).

    ``state_dict()`` counts the indices this iterator has yielded. A
    ``DataLoader`` prefetches ahead of training, so a trainer should rather
    store :meth:`state_after` of the number of samples actually consumed.

    Args:
        n: dataset length.
        seed: base seed of the permutations.
        shuffle: permute each epoch (``False``: 0..n-1 every epoch).
        drop_last: drop the uneven tail instead of padding.
        rank, world_size: this process's DDP rank and the number of ranks.
    """

    def __init__(
        self,
        n: int,
        *,
        seed: int = 0,
        shuffle: bool = True,
        drop_last: bool = False,
        rank: int = 0,
        world_size: int = 1,
    ) -> None:
        if n < 1:
            raise ValueError(f"EpochSampler: n must be >= 1, got {n}")
        if world_size < 1 or not 0 <= rank < world_size:
            raise ValueError(f"EpochSampler: need 0 <= rank < world_size, got rank={rank}, world_size={world_size}")
        if drop_last and n < world_size:
            raise ValueError(f"EpochSampler: {n} samples cannot be split over {world_size} ranks with drop_last")
        self.n, self.seed, self.shuffle, self.drop_last = n, seed, shuffle, drop_last
        self.rank, self.world_size = rank, world_size
        self.epoch = 0
        self.position = 0

    @property
    def epoch_length(self) -> int:
        """Indices per epoch on this rank."""
        if self.drop_last:
            return self.n // self.world_size
        return -(-self.n // self.world_size)

    def epoch_indices(self, epoch: int) -> np.ndarray:
        """This rank's indices of ``epoch``, ``(epoch_length,)`` int64."""
        if self.shuffle:
            order = np.random.default_rng([self.seed, epoch]).permutation(self.n)
        else:
            order = np.arange(self.n)
        total = self.epoch_length * self.world_size
        if total > self.n:
            order = np.concatenate([order, order[: total - self.n]])
        return order[:total][self.rank :: self.world_size]

    def __iter__(self) -> Iterator[int]:
        while True:
            indices = self.epoch_indices(self.epoch)
            while self.position < len(indices):
                index = int(indices[self.position])
                self.position += 1
                yield index
            self.epoch += 1
            self.position = 0

    def state_dict(self) -> dict[str, int]:
        """Where the sequence stands: epoch, position in it, and its identity."""
        return {
            "epoch": self.epoch,
            "position": self.position,
            "n": self.n,
            "seed": self.seed,
            "world_size": self.world_size,
            "shuffle": int(self.shuffle),
            "drop_last": int(self.drop_last),
        }

    def state_after(self, num_samples: int) -> dict[str, int]:
        """The state after ``num_samples`` indices consumed from the very start."""
        if num_samples < 0:
            raise ValueError(f"num_samples must be >= 0, got {num_samples}")
        epoch, position = divmod(int(num_samples), self.epoch_length)
        return {**self.state_dict(), "epoch": epoch, "position": position}

    def load_state_dict(self, state: dict[str, int]) -> None:
        """Continue from ``state``.

        Raises:
            ValueError: the state belongs to a different sequence (dataset
                size, seed, world size, shuffling): resuming would silently
                change which samples are seen.
        """
        mine = self.state_dict()
        for key in ("n", "seed", "world_size", "shuffle", "drop_last"):
            if key in state and int(state[key]) != mine[key]:
                raise ValueError(f"EpochSampler state is for {key}={state[key]}, this sampler has {key}={mine[key]}")
        epoch, position = int(state["epoch"]), int(state["position"])
        if epoch < 0 or not 0 <= position <= self.epoch_length:
            raise ValueError(
                f"EpochSampler state out of range: epoch={epoch}, position={position} "
                f"(epoch length {self.epoch_length})"
            )
        self.epoch, self.position = epoch, position
