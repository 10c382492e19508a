"""Demonstration data: the episode store and the canonical training samples.

* :class:`Episode` — one demonstration as numpy arrays (``episode.py``);
* :class:`EpisodeStore` — zarr v3 folder of episodes, atomic writes, checked
  on open, per-frame reads (``store.py``);
* :class:`EpisodeDataset`, :class:`SamplerConfig`, :func:`collate_samples`,
  :func:`split_episodes`, :class:`EpochSampler` — samples in the format of
  ``docs/contracts.md`` and a resumable, DDP-sharded order (``sampler.py``);
* :func:`random_rescale` — 3DDA's joint RGB/XYZ rescale augmentation, and
  :func:`translate_poses` — a rigid translation of the scene (``augment.py``);
* :func:`make_synthetic_store` — box-reaching scenes with exact geometry for
  tests and smoke runs (``synthetic.py``).

Benchmark converters (``patchalign.envs.rlbench.format``, ``...calvin.format``) turn external formats into
:class:`Episode` objects and are imported on their own.
"""

from __future__ import annotations

import importlib

# Names are resolved on first use: the command-line parser imports ``patchalign.apps.convert``
# (and with it this package), and importing torch and zarr here made ``patchalign --help`` slow.
_LAZY = {
    "RandomRescale": "augment", "random_rescale": "augment", "rescale_rgb_pcd": "augment",
    "translate_poses": "augment", "translation_offsets": "augment",
    "POSE_DIM": "episode", "Episode": "episode", "pcd_from_depth": "episode",
    "EpisodeDataset": "sampler", "EpochSampler": "sampler", "SamplerConfig": "sampler",
    "collate_samples": "sampler", "resample_path": "sampler", "split_episodes": "sampler",
    "CorruptEpisodeError": "store", "EpisodeMeta": "store", "EpisodeStore": "store", "SkippedEpisode": "store",
    "make_synthetic_episode": "synthetic", "make_synthetic_store": "synthetic",
}


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(f"patchalign.data.{_LAZY[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'patchalign.data' has no attribute {name!r}")


__all__ = [
    "POSE_DIM",
    "CorruptEpisodeError",
    "Episode",
    "EpisodeDataset",
    "EpisodeMeta",
    "EpisodeStore",
    "EpochSampler",
    "RandomRescale",
    "SamplerConfig",
    "SkippedEpisode",
    "collate_samples",
    "make_synthetic_episode",
    "make_synthetic_store",
    "pcd_from_depth",
    "random_rescale",
    "rescale_rgb_pcd",
    "resample_path",
    "split_episodes",
]
