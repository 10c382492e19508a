"""Frozen-feature cache: CLIP backbone outputs of every stored frame, computed once.

The CLIP ResNet-50 is frozen, so with image augmentation off its output for a frame never
changes; it was ~40% of 3DDA's training step. The cache stores, per level the pyramid needs
(layers 2–4 for the stride-8 output), an array ``(frames, ncam, C_l, h_l, w_l)`` over all
frames of the store, plus an index from (episode, frame) to a row.

The cache is keyed by everything its content depends on — backbone weights source (and the
regenerated weights' fingerprint for random ones), image size, pyramid stride, cameras,
storage dtype and the store's episodes — and lives in a folder named by that key, so changing
any of them uses (or builds) another cache; a stale or half-built one is never read.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import numpy as np
import torch

from patchalign.data import EpisodeStore, SamplerConfig
from patchalign.encoders.clip_weights import fingerprint, load_clip
from patchalign.encoders.vision import FrozenCLIPResNet, levels_for_stride
from patchalign.configuration import PolicyConfig
from patchalign.train.cache_folder import META_NAME, camera_names, frame_batches, open_or_build, store_key

log = logging.getLogger(__name__)

def sampler_config_for(config) -> SamplerConfig:
    """The SamplerConfig a TrainConfig trains with (same image selection as the trainer)."""
    cfg = config
    return SamplerConfig(
        mode=cfg.data.mode, horizon=cfg.model.horizon, nhist=cfg.model.num_history, cameras=cfg.data.cameras,
        image_size=cfg.model.image_size, trajectory_to_keyframe=cfg.data.trajectory_to_keyframe,
        frame_stride=cfg.data.frame_stride, trajectory_target=cfg.data.trajectory_target,
    )


class FeatureCache:
    """Read access to a built cache (memory-mapped arrays)."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        meta = json.loads((self.folder / META_NAME).read_text())
        self.meta = meta
        self.levels: list[str] = meta["levels"]
        self.offsets: dict[int, int] = {int(k): v for k, v in meta["offsets"].items()}
        self.reopen()

    def reopen(self) -> None:
        self.arrays = {name: np.load(self.folder / f"{name}.npy", mmap_mode="r") for name in self.levels}

    def lookup(self, episodes, frames) -> dict[str, torch.Tensor]:
        """Features of samples ``(episode, frame)``: ``{level: (B, ncam, C, h, w) float32}``."""
        rows = [self.offsets[int(e)] + int(f) for e, f in zip(episodes, frames)]
        # One slice per row, then one stack: numpy's fancy indexing of a memory-mapped array
        # reads the same bytes several times slower
        # (docs/experiments/speed-metaworld-train-throughput.md).
        return {name: torch.from_numpy(np.stack([arr[r] for r in rows]).astype(np.float32, copy=False))
                for name, arr in self.arrays.items()}

    # --- building -------------------------------------------------------------------------
    @staticmethod
    def key(store: EpisodeStore, sampler: SamplerConfig, model: PolicyConfig, backbone: torch.nn.Module,
            dtype: str) -> dict:
        return {
            **store_key(store),
            "backbone_weights": model.backbone_weights,
            "backbone_fingerprint": fingerprint(backbone),
            "image_size": model.image_size,
            "patch_stride": model.patch_stride,
            "cameras": camera_names(store, sampler.cameras),
            "dtype": dtype,
        }

    @classmethod
    def for_training(cls, store: EpisodeStore, sampler: SamplerConfig, model: PolicyConfig, *,
                     folder: str | os.PathLike | None = None, device: torch.device | str = "cpu",
                     build: bool = True, dtype: str = "float32", batch_size: int = 16,
                     progress: bool = True) -> "FeatureCache":
        """Open the cache matching this configuration, building it first if needed.

        Args:
            folder: the caches' root (default: ``<store>.feature_cache`` beside the store); each
                configuration gets its own sub-folder named by the hash of its key.
            build: build a missing cache (else raise ``FileNotFoundError``).
            dtype: storage dtype, ``float32`` (exact) or ``float16``.
            batch_size: frames per backbone call while building.
            progress: show a progress bar while building.
        """
        clip = load_clip(model.backbone_weights, seed=model.backbone_seed, random_init=model.random_backbone_init)
        backbone = FrozenCLIPResNet(clip.visual, levels_for_stride(model.patch_stride))
        key = cls.key(store, sampler, model, backbone, dtype)
        root = Path(folder) if folder else Path(str(Path(store.path).resolve()) + ".feature_cache")

        def fill(tmp: Path) -> None:
            _build(store, sampler, backbone.to(device), key, tmp, dtype, batch_size, torch.device(device), progress)

        return cls(open_or_build(root, key, fill if build else None, what="feature cache"))


@torch.no_grad()
def _build(store: EpisodeStore, sampler: SamplerConfig, backbone: FrozenCLIPResNet, key: dict, tmp: Path,
           dtype: str, batch_size: int, device: torch.device, progress: bool = True) -> None:
    """Fill the empty folder ``tmp`` with the cache of ``key`` (``cache.json`` last)."""
    from tqdm.auto import tqdm

    total = sum(n for _, n in key["episodes"])
    arrays: dict[str, np.ndarray] = {}
    offsets: dict[int, int] = {}
    with tqdm(total=total, desc="feature cache", unit="frame", disable=not progress) as bar:
        for _, frames, row, rgb, _ in frame_batches(store, key["cameras"], batch_size, sampler.output_size, offsets):
            f, c = rgb.shape[:2]
            feats = backbone(rgb.flatten(0, 1).to(device))
            for name, value in feats.items():
                value = value.unflatten(0, (f, c)).cpu().numpy().astype(dtype)
                if name not in arrays:
                    arrays[name] = np.lib.format.open_memmap(
                        tmp / f"{name}.npy", mode="w+", dtype=dtype, shape=(total, *value.shape[1:]))
                arrays[name][row : row + f] = value
            bar.update(f)
    for arr in arrays.values():
        arr.flush()
    meta = {"key": key, "levels": sorted(arrays), "offsets": offsets, "rows": total}
    (tmp / META_NAME).write_text(json.dumps(meta))
