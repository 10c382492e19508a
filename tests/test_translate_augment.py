"""Translation augmentation: the scene, the gripper history and the target move by one offset."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from patchalign.configuration import PolicyConfig
from patchalign.data import collate_samples, make_synthetic_store
from patchalign.data.augment import translate_poses, translation_offsets
from patchalign.policy.modeling import scene_geometry
from patchalign.train.config import DataConfig, TrainConfig, apply_overrides, load_preset
from patchalign.train.trainer import Trainer

pytestmark = pytest.mark.usefixtures("one_torch_thread")

TINY = [
    "model.image_size=32", "model.num_points=128", "model.region_size=8", "model.region_dim=16",
    "model.embedding_dim=24", "model.max_instruction_tokens=8", "optim.batch_size=3", "max_steps=2",
    "log_every=1", "val_every=1000", "checkpoint_every=1000", "val_batches=1", "val_sample_actions=false",
    "best_metric=val/loss", "progress=false", "model.region_min_z=0.02",
]


def test_offsets_are_per_seed_and_within_range():
    half = (0.1, 0.05, 0.0)
    a = translation_offsets([3, 4, 5], half)
    assert a.shape == (3, 3) and a.dtype == torch.float32
    assert torch.equal(a[1], translation_offsets([4], half)[0])  # a sample's offset ignores its batch
    assert not torch.equal(a[0], a[1])
    assert (a[:, 0].abs() <= 0.1).all() and (a[:, 1].abs() <= 0.05).all() and (a[:, 2] == 0).all()
    many = translation_offsets(range(400), half)
    assert many[:, 0].min() < -0.09 and many[:, 0].max() > 0.09  # fills the range, both signs
    with pytest.raises(ValueError, match="three finite values >= 0"):
        translation_offsets([0], (0.1, -0.1, 0.0))
    with pytest.raises(ValueError, match="augment_translate"):
        DataConfig(augment_translate=(0.1, 0.1))


def test_poses_move_and_the_relative_target_does_not():
    history = torch.zeros(2, 3, 8)
    history[..., 6] = 1
    history[..., :3] = torch.randn(2, 3, 3)
    action = history[:, -1:].repeat(1, 4, 1)
    action[..., :3] += torch.randn(2, 4, 3)
    offsets = torch.tensor([[0.1, -0.2, 0.03], [0.0, 0.05, -0.01]])
    out = translate_poses({"gripper_history": history, "action": action, "pcd": torch.ones(2)}, offsets)
    assert torch.allclose(out["gripper_history"][..., :3] - history[..., :3], offsets[:, None].expand(2, 3, 3))
    assert torch.equal(out["gripper_history"][..., 3:], history[..., 3:])
    relative = action[..., :3] - history[:, -1:, :3]
    assert torch.allclose(out["action"][..., :3] - out["gripper_history"][:, -1:, :3], relative, atol=1e-6)
    assert torch.equal(out["pcd"], torch.ones(2)) and torch.equal(out["scene_shift"], offsets)
    assert history[..., :3].abs().sum() > 0 and not torch.equal(out["gripper_history"], history)  # a copy
    with pytest.raises(ValueError, match="already translated"):
        translate_poses(out, offsets)
    with pytest.raises(ValueError, match=r"offsets: expected \(2, 3\)"):
        translate_poses({"gripper_history": history}, offsets[:1])


def test_the_crop_is_the_observed_clouds_and_valid_points_move():
    config = PolicyConfig(image_size=8, workspace_lower=(-0.5, -0.5, 0.0), workspace_upper=(0.5, 0.5, 1.0),
                          region_min_z=0.1)
    pcd = torch.rand(2, 1, 3, 8, 8) * 0.8 - 0.4
    pcd[:, :, 2] = pcd[:, :, 2].abs()
    pcd[0, 0, :, 0, 0] = torch.tensor([0.49, 0.0, 0.5])   # would leave the box if moved +x ...
    pcd[0, 0, :, 0, 1] = torch.tensor([0.55, 0.0, 0.5])   # ... and this one would enter it if moved -x
    pcd[0, 0, :, 0, 2] = torch.tensor([0.0, 0.0, 0.05])   # below the table cut; moved up, still cut
    pcd[1, 0, :, 1, 1] = float("nan")
    shift = torch.tensor([[0.1, 0.0, 0.2], [-0.1, 0.2, 0.0]])
    base = scene_geometry(pcd, config)
    moved = scene_geometry(pcd, config, shift=shift)
    assert torch.equal(base[1], moved[1]) and torch.equal(base[2], moved[2])  # the same pixels kept
    assert bool(moved[1][0, 0, 0, 0]) and not bool(moved[1][0, 0, 0, 1]) and not bool(moved[2][0, 0, 0, 2])
    lo, hi = torch.tensor(config.workspace_lower), torch.tensor(config.workspace_upper)
    expected = ((pcd.permute(0, 1, 3, 4, 2) + shift[:, None, None, None] - lo) / (hi - lo) * 2 - 1).permute(0, 1, 4, 2, 3)
    valid = moved[1].unsqueeze(2).expand_as(pcd)
    assert torch.allclose(moved[0][valid], expected[valid], atol=1e-6)
    assert (moved[0][~valid] == 0).all()


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("translate") / "store"
    make_synthetic_store(path, episodes=3, image_size=32, num_frames=5, mode="keyframe", tasks=("reach_red",))
    return path


def _config(store: Path, *overrides: str) -> TrainConfig:
    return apply_overrides(load_preset("smoke"), [*TINY, f"data.store={json.dumps(str(store))}", *overrides])


def test_the_trainer_moves_training_samples_only(store, tmp_path):
    trainer = Trainer(_config(store, "data.augment_translate=[0.05,0.05,0.02]"), tmp_path / "run")
    raw = collate_samples([trainer.train_set[i] for i in range(3)])
    batch = trainer._prepare(dict(raw), 0, 0, train=True)
    shift = batch["scene_shift"]
    assert shift.shape == (3, 3) and (shift[:, :2].abs() <= 0.05).all() and (shift[:, 2].abs() <= 0.02).all()
    assert torch.allclose(batch["gripper_history"][..., :3] - raw["gripper_history"][..., :3], shift[:, None], atol=1e-6)
    assert torch.allclose(batch["action"][..., :3] - raw["action"][..., :3], shift[:, None], atol=1e-6)
    assert torch.allclose(batch["pcd"], raw["pcd"], equal_nan=True, rtol=0, atol=0)
    again = trainer._prepare(dict(raw), 0, 0, train=True)
    assert torch.equal(again["scene_shift"], shift)  # drawn from the samples' seeds
    assert not torch.equal(trainer._prepare(dict(raw), 1, 0, train=True)["scene_shift"], shift)
    assert "scene_shift" not in trainer._prepare(dict(raw), 0, 0, train=False)
    loss = trainer.policy.compute_losses(batch)["loss"]
    assert torch.isfinite(loss)


def test_cached_regions_still_give_the_live_loss_under_translation(store, tmp_path):
    trainer = Trainer(_config(store, "region_cache=auto", "region_cache_draws=2",
                              "data.augment_translate=[0.1,0.1,0.05]"), tmp_path / "run")
    batch = trainer._prepare(collate_samples([trainer.train_set[i] for i in range(3)]), 0, 0, train=True)
    assert "scene_shift" in batch and "region_keep" in batch
    live = {k: v for k, v in batch.items() if not k.startswith("region_")}
    policy = trainer.policy
    cached_loss = policy.compute_losses(batch)["loss"]
    live_loss = policy.compute_losses(live)["loss"]
    assert torch.allclose(cached_loss, live_loss, rtol=1e-5, atol=1e-6)
    # The shift reaches the loss: the same samples unmoved give another loss.
    unmoved = trainer._prepare(collate_samples([trainer.train_set[i] for i in range(3)]), 0, 0, train=False)
    unmoved.update({k: batch[k] for k in batch if k.startswith("region_") or k in ("sample_seeds", "subset_seeds")})
    assert not torch.allclose(policy.compute_losses(unmoved)["loss"], cached_loss)
