"""Region cache: the point subset, FPS centres and kNN groups of every stored frame, computed once.

The region branch's grouping has no parameters: for a given frame and subset draw it always
gives the same indices. With image augmentation off, a run with ``region_cache`` on draws the
subset of each training sample from ``region_cache_draws`` fixed draws per frame (one picked per
step from the sample's seed) instead of a fresh one, and reads their indices here instead of
running the subset, FPS and kNN in every step. What the cache holds is exactly what the policy
computes live from the same draw seeds (``tests/test_region_cache.py``).

Per frame and draw: ``keep (N',)`` indices into the flattened cloud (cameras, then pixels),
``centers (K,)`` and ``groups (K, M)`` indices into the kept points. The folder is keyed like
the frozen-feature cache (store episodes, cameras, image size, the workspace box, the table
cut, N', K, M, the number of draws), see :mod:`patchalign.train.cache_folder`.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch

from patchalign.configuration import PolicyConfig
from patchalign.data import EpisodeStore, SamplerConfig
from patchalign.encoders.regions import RegionEncoder
from patchalign.fusion import region_cloud
from patchalign.train.cache_folder import META_NAME, camera_names, frame_batches, open_or_build, store_key

FORMAT = 1


def draw_seed(episode: int, frame: int, draw: int) -> int:
    """The subset seed of ``draw`` of a frame: the same in every run on the store."""
    from patchalign.train.trainer import sample_seed

    return sample_seed(0x5B5E7, episode, frame, draw)


class RegionCache:
    """Read access to a built region cache (memory-mapped index arrays)."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.meta = json.loads((self.folder / META_NAME).read_text())
        self.draws = int(self.meta["key"]["draws"])
        self.offsets = {int(k): v for k, v in self.meta["offsets"].items()}
        self.arrays = {name: np.load(self.folder / f"{name}.npy", mmap_mode="r") for name in ("keep", "centers", "groups")}

    def lookup(self, episodes, frames, draws) -> dict[str, torch.Tensor]:
        """``region_keep (B, N')``, ``region_centers (B, K)``, ``region_groups (B, K, M)`` (int64)
        of samples ``(episode, frame)`` and their draw numbers."""
        rows = [self.offsets[int(e)] + int(f) for e, f in zip(episodes, frames)]
        picks = [int(d) for d in draws]
        if any(not 0 <= d < self.draws for d in picks):
            raise ValueError(f"draws must lie in [0, {self.draws}), got {picks}")
        return {f"region_{name}": torch.from_numpy(np.asarray(arr[rows, picks], dtype=np.int64))
                for name, arr in self.arrays.items()}

    @staticmethod
    def key(store: EpisodeStore, sampler: SamplerConfig, model: PolicyConfig, draws: int) -> dict:
        return {
            "format": FORMAT,
            **store_key(store),
            "cameras": camera_names(store, sampler.cameras),
            "image_size": model.image_size,
            "workspace": [list(model.workspace_lower), list(model.workspace_upper)],
            "region_min_z": model.region_min_z,
            "region_floor_from_observation": model.region_floor_from_observation,
            "num_points": model.num_points,
            "num_regions": model.num_regions,
            "region_size": model.region_size,
            "draws": draws,
        }

    @classmethod
    def for_training(cls, store: EpisodeStore, sampler: SamplerConfig, model: PolicyConfig, *, draws: int,
                     folder: str | os.PathLike | None = None, build: bool = True,
                     batch_size: int = 16) -> "RegionCache":
        """Open the cache matching this configuration, building it first if needed.

        Args:
            draws: subset draws per frame (``TrainConfig.region_cache_draws``).
            folder: the caches' root (default: ``<store>.region_cache`` beside the store).
            build: build a missing cache (else raise ``FileNotFoundError``).
        """
        key = cls.key(store, sampler, model, draws)
        root = Path(folder) if folder else Path(str(Path(store.path).resolve()) + ".region_cache")

        def fill(tmp: Path) -> None:
            _build(store, sampler, model, key, tmp, batch_size)

        return cls(open_or_build(root, key, fill if build else None, what="region cache"))


@torch.no_grad()
def _build(store: EpisodeStore, sampler: SamplerConfig, model: PolicyConfig, key: dict, tmp: Path,
           batch_size: int) -> None:
    from patchalign.data.sampler import region_floor_of
    from patchalign.policy.modeling import scene_geometry

    encoder = RegionEncoder(num_points=model.num_points, num_regions=model.num_regions,
                            region_size=model.region_size, out_dim=1, offset_scale=1.0).eval()
    cameras, draws = key["cameras"], key["draws"]
    total = sum(n for _, n in key["episodes"])
    index_dtype = np.int16 if model.num_points <= np.iinfo(np.int16).max else np.int32
    arrays = {
        "keep": np.lib.format.open_memmap(tmp / "keep.npy", mode="w+", dtype=np.int32,
                                          shape=(total, draws, model.num_points)),
        "centers": np.lib.format.open_memmap(tmp / "centers.npy", mode="w+", dtype=index_dtype,
                                             shape=(total, draws, model.num_regions)),
        "groups": np.lib.format.open_memmap(tmp / "groups.npy", mode="w+", dtype=index_dtype,
                                            shape=(total, draws, model.num_regions, model.region_size)),
    }
    offsets: dict[int, int] = {}
    for ep, frames, row, _, pcd in frame_batches(store, cameras, batch_size, sampler.output_size, offsets):
        # The episode's own table cut, as the training batch carries it (region_floor).
        floor = torch.full((len(frames),), region_floor_of(store.episode_meta(ep)))
        pcd_norm, pixel_valid, region_valid = scene_geometry(
            pcd, model, floor=floor if model.region_floor_from_observation else None)
        points, valid = region_cloud(pcd_norm, pixel_valid if region_valid is None else region_valid)
        for d in range(draws):
            generators = [torch.Generator().manual_seed(draw_seed(ep, f, d)) for f in frames]
            keep, centers, groups = encoder.group_indices(points, valid, generators)
            arrays["keep"][row : row + len(frames), d] = keep.numpy()
            arrays["centers"][row : row + len(frames), d] = centers.numpy()
            arrays["groups"][row : row + len(frames), d] = groups.numpy()
    for arr in arrays.values():
        arr.flush()
    (tmp / META_NAME).write_text(json.dumps({"key": key, "offsets": offsets, "rows": total}))


__all__ = ["RegionCache", "draw_seed"]
