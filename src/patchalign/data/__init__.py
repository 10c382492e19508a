"""Demonstration data: the episode store and the canonical training samples.

* :class:`Episode` — one demonstration as numpy arrays (``episode.py``);
* :class:`EpisodeStore` — zarr v3 folder of episodes, atomic writes, checked
  on open, per-frame reads (``store.py``);
* :class:`EpisodeDataset`, :class:`SamplerConfig`, :func:`collate_samples`,
  :func:`split_episodes`, :class:`EpochSampler` — samples in the format of
  ``docs/contracts.md`` and a resumable, DDP-sharded order (``sampler.py``);
* :func:`random_rescale` — 3DDA's joint RGB/XYZ rescale augmentation
  (``augment.py``);
* :func:`make_synthetic_store` — box-reaching scenes with exact geometry for
  tests and smoke runs (``synthetic.py``).

Benchmark readers (``patchalign.data.readers``) convert external formats into
:class:`Episode` objects and are imported on their own.
"""

from patchalign.data.augment import RandomRescale, random_rescale, rescale_rgb_pcd
from patchalign.data.episode import POSE_DIM, Episode, pcd_from_depth
from patchalign.data.sampler import (
    EpisodeDataset,
    EpochSampler,
    SamplerConfig,
    collate_samples,
    resample_path,
    split_episodes,
)
from patchalign.data.store import CorruptEpisodeError, EpisodeMeta, EpisodeStore, SkippedEpisode
from patchalign.data.synthetic import make_synthetic_episode, make_synthetic_store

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
