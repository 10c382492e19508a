"""The region cache: the cached subset, FPS centres and kNN groups are the live computation's."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from patchalign.data import EpisodeStore, collate_samples, make_synthetic_store
from patchalign.train.config import TrainConfig, apply_overrides, load_preset
from patchalign.train.feature_cache import sampler_config_for
from patchalign.train.region_cache import RegionCache
from patchalign.train.trainer import Trainer

TINY = [
    "model.image_size=32", "model.num_points=128", "model.region_size=8", "model.region_dim=16",
    "model.embedding_dim=24", "model.max_instruction_tokens=8", "optim.batch_size=3", "max_steps=2",
    "log_every=1", "val_every=1000", "checkpoint_every=1000", "val_batches=1", "val_sample_actions=false",
    "best_metric=val/loss", "progress=false", "model.region_min_z=0.02", "model.num_cameras=2",
]

pytestmark = pytest.mark.usefixtures("one_torch_thread")
CACHED_KEYS = ("region_keep", "region_centers", "region_groups")


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("regions") / "store"
    make_synthetic_store(path, episodes=3, image_size=32, num_frames=5, mode="keyframe", tasks=("reach_red",),
                         cameras=("front", "top"))
    return path


def tiny_config(store: Path, *overrides: str) -> TrainConfig:
    return apply_overrides(load_preset("smoke"), [*TINY, f"data.store={json.dumps(str(store))}", *overrides])


def _loss_and_gradients(policy, batch):
    policy.zero_grad(set_to_none=True)
    loss = policy.compute_losses(batch)["loss"]
    loss.backward()
    return loss.detach(), {n: p.grad.clone() for n, p in policy.named_parameters() if p.grad is not None}


def _prepared_batch(trainer: Trainer, step: int = 0) -> dict:
    samples = collate_samples([trainer.train_set[i] for i in range(3)])
    return trainer._prepare(samples, step, 0, train=True)


@pytest.mark.parametrize("fusion", ["patchalign", "global_token"])
def test_cached_regions_give_the_live_loss_and_gradients(store, tmp_path, fusion):
    trainer = Trainer(tiny_config(store, "region_cache=auto", f"model.fusion={json.dumps(fusion)}",
                                  "region_cache_draws=3"), tmp_path / "run")
    assert trainer.region_cache is not None and trainer.region_cache.draws == 3
    batch = _prepared_batch(trainer)
    assert batch["region_keep"].shape == (3, 128) and batch["region_groups"].shape[1:] == (32, 8)
    live = {k: v for k, v in batch.items() if k not in CACHED_KEYS}  # the same draws, computed
    policy = trainer.policy
    loss, grads = _loss_and_gradients(policy, batch)
    live_loss, live_grads = _loss_and_gradients(policy, live)
    assert torch.equal(loss, live_loss)
    assert grads.keys() == live_grads.keys() and all(torch.equal(grads[k], live_grads[k]) for k in grads)
    # The check has teeth: other groups (the batch's samples' groups swapped) change the gradients.
    swapped = {**batch, **{k: batch[k].roll(1, dims=0) for k in ("region_keep", "region_centers", "region_groups")}}
    _, swapped_grads = _loss_and_gradients(policy, swapped)
    assert any(not torch.equal(swapped_grads[k], grads[k]) for k in grads if k.startswith("fusion."))


def test_cached_regions_cut_each_episode_at_its_own_recorded_floor(store, tmp_path):
    """With region_floor_from_observation the cache is built with each episode's recorded
    support height, as the live step cuts it from the batch's region_floor."""
    source = EpisodeStore.open(store)
    floors = EpisodeStore.create(tmp_path / "floors")
    for i, height in enumerate((0.05, None, 0.12)):
        episode = source[i]
        episode.meta = {**(episode.meta or {}), **({} if height is None else {"region_floor_z": height})}
        floors.write_episode(episode)
    trainer = Trainer(tiny_config(floors.path, "region_cache=auto", "region_cache_draws=2",
                                  "model.region_floor_from_observation=true"), tmp_path / "run")
    batch = _prepared_batch(trainer)
    assert not torch.isnan(batch["region_floor"]).all()
    live = {k: v for k, v in batch.items() if k not in CACHED_KEYS}
    loss, grads = _loss_and_gradients(trainer.policy, batch)
    live_loss, live_grads = _loss_and_gradients(trainer.policy, live)
    assert torch.equal(loss, live_loss) and all(torch.equal(grads[k], live_grads[k]) for k in grads)
    # Without the floors the live step cuts elsewhere: the check can fail.
    cut_globally = {**live, "region_floor": torch.full_like(batch["region_floor"], float("nan"))}
    other_loss, _ = _loss_and_gradients(trainer.policy, cut_globally)
    assert not torch.equal(other_loss, live_loss)


def test_the_draws_of_a_frame_differ_and_stay_fixed(store, tmp_path):
    config = tiny_config(store, "region_cache=auto")
    cache = RegionCache.for_training(EpisodeStore.open(store), sampler_config_for(config), config.model, draws=4,
                                     folder=tmp_path)
    keeps = [cache.lookup([1], [2], [d])["region_keep"][0] for d in range(4)]
    assert all(not torch.equal(keeps[0], k) for k in keeps[1:])
    again = RegionCache.for_training(EpisodeStore.open(store), sampler_config_for(config), config.model, draws=4,
                                     folder=tmp_path, build=False)
    assert torch.equal(again.lookup([1], [2], [3])["region_keep"][0], keeps[3])
    with pytest.raises(ValueError, match=r"draws must lie in \[0, 4\)"):
        cache.lookup([1], [2], [4])
    # Another geometry setting is another cache.
    other = tiny_config(store, "model.num_points=64")
    with pytest.raises(FileNotFoundError, match="no region cache"):
        RegionCache.for_training(EpisodeStore.open(store), sampler_config_for(other), other.model, draws=4,
                                 folder=tmp_path, build=False)


def test_training_with_the_region_cache_and_what_it_refuses(store, tmp_path):
    trainer = Trainer(tiny_config(store, "region_cache=auto"), tmp_path / "run")
    summary = trainer.fit()
    assert summary["step"] == 2 and torch.isfinite(torch.tensor(summary["val/loss"]))
    assert Trainer(tiny_config(store, "region_cache=auto", 'model.fusion="baseline"'),
                   tmp_path / "baseline").region_cache is None  # no region branch, nothing to cache
    with pytest.raises(ValueError, match="region_cache needs data.augment_rescale=false"):
        tiny_config(store, "region_cache=auto", "data.augment_rescale=true")
    with pytest.raises(ValueError, match="region_cache_draws must be >= 1"):
        tiny_config(store, "region_cache=auto", "region_cache_draws=0")
    with pytest.raises(ValueError, match="region_cache"):  # it changes what a run learns: fixed at resume
        Trainer(tiny_config(store, "max_steps=3"), tmp_path / "run", resume=tmp_path / "run")
