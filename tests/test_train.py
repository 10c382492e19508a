"""The trainer (issue 3): exact resume, checkpoints, best selection, signals, config errors, CLI.

Every run here is a tiny policy (32² images, C = 24) on a tiny synthetic store, one intra-op
thread (two threads on a shared 2-core machine are ~10× slower, not faster). The module-scoped
``reference`` run (4 steps in one go, checkpoints at 2 and 4) is what the resume tests compare
against, bit for bit.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from patchalign.data import CorruptEpisodeError, collate_samples, make_synthetic_store
from patchalign.policy.modeling import PatchAlignPolicy
from patchalign.train import checkpoint as ckpt
from patchalign.train.config import OptimConfig, TrainConfig, apply_overrides, load_preset, preset_names
from patchalign.train.metrics import TRIVIAL_PREDICTORS, position_rotation_openness_errors, trivial_predictions
from patchalign.train.trainer import Trainer, ema_decay_at, lr_factor, planned_schedule_end

# 32² images, 128 points: small enough for ~0.2 s steps on one busy core.
TINY = [
    "model.image_size=32", "model.num_points=128", "model.region_size=8", "model.region_dim=16",
    "model.embedding_dim=24", "model.max_instruction_tokens=8",
    "optim.batch_size=2", "max_steps=4", "log_every=1", "val_every=1000", "checkpoint_every=2",
    "val_batches=1", "val_sample_actions=false", "best_metric=val/loss", "keep_last=3", "progress=false",
]


# Tiny steps: one thread is faster than two on a shared machine (see conftest).
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def make_store(path: Path, episodes: int = 4, **kwargs):
    """One task, 6 frames per episode: 3 training episodes (6 samples) + 1 validation episode."""
    kwargs.setdefault("tasks", ("reach_red",))
    return make_synthetic_store(path, episodes=episodes, image_size=32, num_frames=6, mode="keyframe", **kwargs)


def tiny_config(store: Path, *overrides: str) -> TrainConfig:
    return apply_overrides(load_preset("smoke"), [*TINY, f"data.store={json.dumps(str(store))}", *overrides])


def weights(trainer: Trainer) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in trainer.policy.trainable_state_dict().items()}


def assert_same_tensors(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    different = [k for k in a if not torch.equal(a[k], b[k])]
    assert not different, f"tensors differ: {different[:5]}"


def assert_same_optimizer(a: torch.optim.Optimizer, b: torch.optim.Optimizer) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert sa["param_groups"] == sb["param_groups"]
    assert sa["state"].keys() == sb["state"].keys() and sa["state"]
    for i in sa["state"]:
        for key, value in sa["state"][i].items():
            assert torch.equal(value, sb["state"][i][key]), (i, key)


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("train") / "store"
    make_store(path)
    return path


@pytest.fixture(scope="module")
def reference(store, tmp_path_factory):
    """4 steps in one go (checkpoints at steps 2 and 4)."""
    out = tmp_path_factory.mktemp("reference")
    trainer = Trainer(tiny_config(store), out)
    summary = trainer.fit()
    assert summary["step"] == 4 and summary["stopped_by"] == "max_steps"
    return {"out": out, "trainer": trainer, "weights": weights(trainer)}


# --- exact resume ---------------------------------------------------------------------------
def test_resume_from_run_folder_is_bit_identical(store, reference, tmp_path):
    first = Trainer(tiny_config(store, "max_steps=2"), tmp_path)
    first.fit()
    halfway = weights(first)
    assert any(not torch.equal(halfway[k], reference["weights"][k]) for k in halfway), "steps 3-4 changed nothing"
    second = Trainer(tiny_config(store, "max_steps=4"), tmp_path, resume=tmp_path)
    assert second.step == 2 and second.samples_consumed == 4
    second.fit()
    assert second.step == 4
    assert_same_tensors(weights(second), reference["weights"])
    assert_same_optimizer(second.optimizer, reference["trainer"].optimizer)
    assert second.scheduler.state_dict() == reference["trainer"].scheduler.state_dict()


def test_a_resumed_run_updates_with_this_versions_adam_kernel(store, tmp_path, monkeypatch):
    # A checkpoint's optimiser groups name the kernel of the run that wrote them (an older run:
    # foreach); the resumed run keeps its own choice, which changes no update beyond rounding.
    import patchalign.train.trainer as trainer_module

    monkeypatch.setattr(trainer_module, "optimizer_kernels", lambda device: {"fused": None, "foreach": True})
    Trainer(tiny_config(store, "max_steps=2"), tmp_path).fit()
    monkeypatch.undo()
    resumed = Trainer(tiny_config(store, "max_steps=4"), tmp_path, resume=tmp_path)
    assert all(g["fused"] is True and not g["foreach"] for g in resumed.optimizer.param_groups)
    resumed.fit()
    assert resumed.step == 4


def test_the_time_budget_counts_the_training_before_a_resume(store, tmp_path):
    first = Trainer(tiny_config(store, "max_steps=2"), tmp_path)
    first.fit()
    assert first.train_seconds > 0
    second = Trainer(tiny_config(store, "max_steps=6", "time_budget_minutes=30"), tmp_path, resume=tmp_path)
    assert second.train_seconds == first.train_seconds  # saved with the checkpoint
    second.train_seconds = 30 * 60  # as if the earlier calls had used the whole budget
    summary = second.fit()
    # A budget restarted at resume would train on to max_steps; the spent one stops at the first check.
    assert summary["stopped_by"] == "time_budget" and second.step == 3


def test_a_second_trainer_into_the_same_run_folder_is_refused(store, tmp_path):
    from patchalign.locks import exclusive_lock
    from patchalign.train.trainer import RUN_LOCK_NAME

    # flock conflicts between two opens of the file even in one process: this stands in for
    # another process training into the folder.
    with exclusive_lock(tmp_path / RUN_LOCK_NAME, holder="pid 1 on elsewhere"):
        with pytest.raises(RuntimeError, match=r"another process is training into .*pid 1 on elsewhere"):
            Trainer(tiny_config(store, "max_steps=1"), tmp_path).fit()
    assert not (tmp_path / "checkpoints").exists()  # refused before anything was written
    assert Trainer(tiny_config(store, "max_steps=1"), tmp_path).fit()["step"] == 1  # free again


def test_resume_from_a_checkpoint_folder(store, reference, tmp_path):
    folder = reference["out"] / "checkpoints" / "00000002"
    trainer = Trainer(tiny_config(store), tmp_path, resume=folder)
    assert trainer.step == 2
    trainer.fit()
    assert_same_tensors(weights(trainer), reference["weights"])
    assert_same_optimizer(trainer.optimizer, reference["trainer"].optimizer)


def test_resume_with_ema_accumulation_augmentation_clipping_and_cosine(store, tmp_path):
    extra = ["optim.ema=true", "optim.ema_decay=0.9", "optim.grad_accumulation=2", "data.augment_rescale=true",
             "optim.grad_clip=0.5", "optim.schedule=cosine", "optim.warmup_steps=1"]
    whole = Trainer(tiny_config(store, *extra, "max_steps=3", "checkpoint_every=100"), tmp_path / "whole")
    whole.fit()
    split = Trainer(tiny_config(store, *extra, "max_steps=1"), tmp_path / "split")
    split.fit()
    split = Trainer(tiny_config(store, *extra, "max_steps=3"), tmp_path / "split", resume=tmp_path / "split")
    split.fit()
    assert_same_tensors(weights(split), weights(whole))
    # The EMA warm-up (on by default) is still ramping at updates 1-3 (decay < 0.9), so a count
    # restarted at resume would average differently.
    assert split.ema_updates == whole.ema_updates == 3
    assert ckpt.load_training_state(tmp_path / "split" / "checkpoints" / "00000001")["ema_updates"] == 1
    assert_same_tensors(split.ema, whole.ema)
    assert_same_optimizer(split.optimizer, whole.optimizer)
    assert any(not torch.equal(split.ema[k], p) for k, p in split.policy.named_parameters() if k in split.ema)
    # An EMA run's checkpoint holds the EMA weights (the validated, deployable ones).
    saved = load_file(str(tmp_path / "whole" / "checkpoints" / "last" / "model.safetensors"))
    assert_same_tensors({k: saved[k] for k in whole.ema}, whole.ema)


# --- schedules and EMA --------------------------------------------------------------------
def test_lr_factor_warms_up_linearly_then_follows_the_cosine():
    cosine = OptimConfig(schedule="cosine", warmup_steps=4, min_lr_ratio=0.1)
    # Steps 0-3 warm up to 1; the cosine starts at 1 at step 4, is halfway (0.55) at step 9 and
    # ends at min_lr_ratio at max_steps = 14, where it stays.
    expected = {0: 0.25, 1: 0.5, 3: 1.0, 4: 1.0, 9: 0.55, 14: 0.1, 20: 0.1}
    assert {s: lr_factor(s, cosine, 14) for s in expected} == pytest.approx(expected)
    constant = OptimConfig(warmup_steps=2)
    assert [lr_factor(s, constant, 14) for s in (0, 1, 2, 13)] == [0.5, 1.0, 1.0, 1.0]
    assert [lr_factor(s, OptimConfig(), 14) for s in (0, 13)] == [1.0, 1.0]


def test_the_trainer_steps_with_the_documented_learning_rates(store, tmp_path):
    trainer = Trainer(tiny_config(store, "max_steps=3", "optim.schedule=cosine", "optim.warmup_steps=1",
                                  "optim.min_lr_ratio=0.5", "checkpoint_every=100"), tmp_path)
    used = []
    trainer.optimizer.register_step_pre_hook(lambda opt, args, kwargs: used.append(opt.param_groups[0]["lr"]))
    trainer.fit()
    lr = trainer.config.optim.lr
    # Step 0 warms up to the full rate (1 warm-up step); steps 1, 2: the cosine at 0/2 and 1/2.
    assert used == pytest.approx([lr, lr, lr * 0.75])


def test_ema_decay_warms_up_to_the_configured_decay():
    assert ema_decay_at(1, 0.999, True) == pytest.approx(2 / 11)
    assert ema_decay_at(10, 0.999, True) == pytest.approx(0.55)
    assert ema_decay_at(8989, 0.999, True) == pytest.approx(8990 / 8999)  # the last ramp update
    assert ema_decay_at(8990, 0.999, True) == 0.999
    assert ema_decay_at(5, 0.5, True) == pytest.approx(0.4) and ema_decay_at(20, 0.5, True) == 0.5
    assert ema_decay_at(1, 0.999, False) == 0.999
    with pytest.raises(ValueError, match="from 1"):
        ema_decay_at(0, 0.999, True)


@pytest.mark.parametrize("warmup, decay", [(True, 2 / 11), (False, 0.999)], ids=["warmup", "no_warmup"])
def test_the_first_ema_update_uses_the_effective_decay(store, tmp_path, warmup, decay):
    trainer = Trainer(tiny_config(store, "max_steps=1", "optim.ema=true", f"optim.ema_warmup={str(warmup).lower()}",
                                  "checkpoint_every=100"), tmp_path)
    initial = {k: v.clone() for k, v in trainer.ema.items()}
    trainer.fit()
    params = dict(trainer.policy.named_parameters())
    assert trainer.ema_updates == 1
    for name, value in trainer.ema.items():
        expected = decay * initial[name] + (1 - decay) * params[name].detach()
        torch.testing.assert_close(value, expected, rtol=1e-5, atol=1e-6)


def test_the_fused_adam_step_is_the_per_parameter_step(store, tmp_path):
    # The trainer's Adam runs fused on a CPU (one pass per parameter for all update terms); from
    # the same (clipped) gradients and learning rates it must move the weights as torch's
    # per-parameter loop does, over steps with warm-up and cosine.
    trainer = Trainer(tiny_config(store, "max_steps=3", "checkpoint_every=100"), tmp_path)
    params = list(trainer.policy.trainable_parameters())
    group = trainer.optimizer.param_groups[0]
    assert group["fused"] is True and not group["foreach"]
    shadow = [p.detach().clone().requires_grad_(True) for p in params]
    reference = torch.optim.Adam(shadow, lr=group["lr"], betas=group["betas"], weight_decay=group["weight_decay"],
                                 foreach=False)
    real_step = trainer.optimizer.step

    def step_both(*args, **kwargs):
        for s, p in zip(shadow, params):
            s.grad = None if p.grad is None else p.grad.clone()
        reference.param_groups[0]["lr"] = trainer.optimizer.param_groups[0]["lr"]
        reference.step()
        return real_step(*args, **kwargs)

    trainer.optimizer.step = step_both
    initial = [p.detach().clone() for p in params]
    batches = trainer._batches()
    for _ in range(3):
        trainer.train_step(batches)
    assert sum(not torch.equal(p.detach(), p0) for p, p0 in zip(params, initial)) > len(params) // 2
    for s, p in zip(shadow, params):
        torch.testing.assert_close(p.detach(), s.detach(), rtol=1e-6, atol=1e-7)


def test_the_budget_plan_fits_the_steps_left_within_bounds():
    # 1000 s left at 0.5 s/step: 0.97 * 1000 / 0.5 = 1940 steps after step 100
    assert planned_schedule_end(100, 0.5, 1000.0, 6000) == 2040
    assert planned_schedule_end(100, 0.5, 1000.0, 1500) == 1500  # never past max_steps
    assert planned_schedule_end(100, 0.5, -5.0, 6000) == 101  # out of budget: end after this step
    with pytest.raises(ValueError, match="seconds_per_step"):
        planned_schedule_end(100, 0.0, 1000.0, 6000)


def test_schedule_horizon_budget_needs_a_budget(store):
    with pytest.raises(ValueError, match="time_budget_minutes"):
        tiny_config(store, "schedule_horizon=\"budget\"")
    with pytest.raises(ValueError, match="schedule_horizon"):
        tiny_config(store, "schedule_horizon=\"steps\"", "time_budget_minutes=1")


BUDGET_PLAN_SETS = ("max_steps=1000", "time_budget_minutes=0.5", "schedule_horizon=\"budget\"",
                    "optim.warmup_steps=0", "optim.schedule=\"cosine\"", "optim.min_lr_ratio=0.1",
                    "checkpoint_every=25", "val_every=25", "log_every=1000")


def _one_second_steps(trainer, monkeypatch):
    """Make every training step of ``trainer`` take exactly one second of a fake clock."""
    import types

    from patchalign.train import trainer as trainer_module

    clock = {"t": 0.0}
    monkeypatch.setattr(trainer_module, "time", types.SimpleNamespace(
        monotonic=lambda: clock["t"], perf_counter=trainer_module.time.perf_counter))
    real_step = trainer.train_step

    def one_second_step(batches):
        clock["t"] += 1.0
        return real_step(batches)

    trainer.train_step = one_second_step
    return trainer


def test_a_budgeted_run_ends_its_schedule_where_the_budget_runs_out(store, tmp_path, monkeypatch):
    # Every step takes one second; a 30 s budget, no warm-up: the plan at step 20 (timed from
    # step 1: 1 s/step) leaves 10 s, 0.97 * 10 -> 9 more steps: the schedule and the run end at
    # step 29, the learning rate fully decayed, with max_steps far away.
    trainer = _one_second_steps(Trainer(tiny_config(store, *BUDGET_PLAN_SETS), tmp_path), monkeypatch)
    summary = trainer.fit()
    assert (summary["stopped_by"], summary["step"], summary["schedule_end"]) == ("planned_steps", 29, 29)
    lr = trainer.config.optim.lr
    assert trainer.scheduler.get_last_lr()[0] == pytest.approx(0.1 * lr)
    # the plan is part of the training state: a resumed run keeps its schedule
    resumed = Trainer(tiny_config(store, *BUDGET_PLAN_SETS), tmp_path, resume=tmp_path / "checkpoints" / "00000025")
    assert resumed.step == 25 and resumed.schedule_end == 29
    assert resumed.scheduler.get_last_lr()[0] == pytest.approx(lr * lr_factor(25, resumed.config.optim, 29))


def test_budget_plans_shared_by_peers_end_at_the_slowest_plan(store, tmp_path, monkeypatch):
    from patchalign.train.schedule_peers import plan_path, publish_plan, published_plans

    peers = tmp_path / "plans"
    publish_plan(peers, tmp_path / "slower_variant", 23)  # a peer that fits fewer steps in the budget
    run_dir = tmp_path / "run"
    trainer = _one_second_steps(Trainer(tiny_config(store, *BUDGET_PLAN_SETS, f"schedule_peers={json.dumps(str(peers))}"),
                                        run_dir), monkeypatch)
    summary = trainer.fit()
    # it published its own plan (29, the test above) but ends at the peer's, lr fully decayed,
    # and once finished publishes the step it ended at
    assert (summary["stopped_by"], summary["step"], summary["schedule_end"]) == ("planned_steps", 23, 23)
    assert trainer.scheduler.get_last_lr()[0] == pytest.approx(0.1 * trainer.config.optim.lr)
    assert published_plans(peers) == {str((tmp_path / "slower_variant").resolve()): 23, str(run_dir.resolve()): 23}
    # a peer's plan goes up (its machine got faster): the group follows it
    from patchalign.train.schedule_peers import shared_schedule_end

    publish_plan(peers, tmp_path / "slower_variant", 40)
    assert shared_schedule_end(peers, run_dir, 29, step=20) == 29
    assert shared_schedule_end(peers, run_dir, 29, step=35) == 36  # already past the group's end
    plan_path(peers, tmp_path / "x").write_text("[1, 2]")
    with pytest.raises(ValueError, match="not a schedule plan"):
        published_plans(peers)
    with pytest.raises(ValueError, match="schedule_peers"):
        tiny_config(store, f"schedule_peers={json.dumps(str(peers))}")


def test_a_finished_run_binds_its_peers_to_the_steps_it_reached(store, tmp_path, monkeypatch):
    from patchalign.train.schedule_peers import published_plans, shared_schedule_end

    peers = tmp_path / "plans"
    # max_steps beyond what 30 one-second steps allow and no plan before the budget runs out
    # (warm-up longer than the budget): the budget clock stops it at step 30
    sets = (*BUDGET_PLAN_SETS, "optim.warmup_steps=40", f"schedule_peers={json.dumps(str(peers))}")
    trainer = _one_second_steps(Trainer(tiny_config(store, *sets), tmp_path / "run"), monkeypatch)
    summary = trainer.fit()
    assert (summary["stopped_by"], summary["step"]) == ("time_budget", 30)
    assert published_plans(peers) == {str((tmp_path / "run").resolve()): 30}
    # a peer planning after it (trained next, or on a core this run freed) ends there too
    assert shared_schedule_end(peers, tmp_path / "next", 45, step=20) == 30


# --- validation beside trivial predictors ----------------------------------------------------
def test_validation_logs_trivial_predictors_on_the_same_samples(store, tmp_path):
    trainer = Trainer(tiny_config(store, "max_steps=1", "val_every=1", "val_batches=0", "val_sample_actions=true",
                                  "best_metric=val/position_error_cm", "checkpoint_every=100"), tmp_path)
    summary = trainer.fit()
    metrics = ("position_error_cm", "rotation_error_deg", "openness_accuracy")
    expected = {f"val/{p}{m}" for p in ("", "hold_still/", "constant_velocity/") for m in metrics}
    expected |= {"val/beats_hold_still", "val/beats_constant_velocity"}
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    val_row = next(r for r in rows if "val/loss" in r)
    for logged in (summary, val_row, trainer.history[-1]):
        assert expected <= set(logged), expected - set(logged)
    for name in TRIVIAL_PREDICTORS:
        beats = summary["val/position_error_cm"] < summary[f"val/{name}/position_error_cm"]
        assert summary[f"val/beats_{name}"] == float(beats)
    # val_batches=0 validates on every validation sample: the trivial errors are the whole split's.
    batch = collate_samples([trainer.val_set[i] for i in range(len(trainer.val_set))])
    target = batch["action"].float()
    for name, pred in trivial_predictions(batch["gripper_history"].float(), target.shape[1]).items():
        for metric, value in position_rotation_openness_errors(pred, target).items():
            assert summary[f"val/{name}/{metric}"] == pytest.approx(float(value.mean()), rel=1e-5, abs=1e-6)


def test_loader_workers_do_not_change_the_sample_order(store, reference, tmp_path):
    trainer = Trainer(tiny_config(store, "data.num_workers=1"), tmp_path)
    trainer.fit()
    assert_same_tensors(weights(trainer), reference["weights"])


# --- checkpoints -----------------------------------------------------------------------------
def test_checkpoint_loads_as_a_policy_and_holds_the_full_config(reference):
    trainer, root = reference["trainer"], reference["out"] / "checkpoints"
    assert os.readlink(root / "last") == "00000004"
    folder = ckpt.resolve_checkpoint(reference["out"])
    assert folder == (root / "00000004").resolve()
    meta = ckpt.read_checkpoint_config(folder)
    assert TrainConfig.from_dict(meta["train_config"]) == trainer.config
    assert meta["step"] == 4
    loaded = PatchAlignPolicy.from_pretrained(folder).eval()
    assert_same_tensors(loaded.trainable_state_dict(), reference["weights"])
    batch = trainer._prepare(collate_samples([trainer.val_set[0], trainer.val_set[1]]), -1, 0, train=False)
    batch = {k: v for k, v in batch.items() if k not in ("action", "sample_seeds")}
    trainer.policy.eval()
    expected = trainer.policy.predict_action(batch, generator=torch.Generator().manual_seed(3))
    got = loaded.predict_action(batch, generator=torch.Generator().manual_seed(3))
    assert torch.equal(got, expected)


def _fake_save(folder: Path) -> None:
    (folder / "config.json").write_text("{}")
    (folder / "model.safetensors").write_bytes(b"w")


def _write(run: Path, step: int, **kwargs) -> Path:
    return ckpt.write_checkpoint(run, step, save_model=_fake_save, train_config={"step": step},
                                 state={"step": step}, **kwargs)


def test_half_written_checkpoints_are_never_picked_up(tmp_path):
    _write(tmp_path, 10)
    _write(tmp_path, 20)
    root = tmp_path / "checkpoints"
    # A crash mid-write leaves a temp folder (even with a state file) and maybe a bare step folder.
    stale = root / ".tmp-30-deadbeef"
    shutil.copytree(root / "00000020", stale)
    (root / "00000040").mkdir()
    (root / "00000040" / "config.json").write_text("{}")
    assert ckpt.resolve_checkpoint(tmp_path) == (root / "00000020").resolve()
    (root / "last").unlink()  # killed between the rename and the pointer update
    assert ckpt.resolve_checkpoint(tmp_path) == root / "00000020"
    with pytest.raises(ValueError, match="being written"):
        ckpt.resolve_checkpoint(stale)
    _write(tmp_path, 30)  # the next save clears stale temp folders
    assert not stale.exists() and os.readlink(root / "last") == "00000030"
    with pytest.raises(FileNotFoundError, match="neither a checkpoint folder"):
        ckpt.resolve_checkpoint(tmp_path / "nothing")


def test_pruning_keeps_last_and_best(tmp_path):
    for step in range(1, 7):
        _write(tmp_path, step, mark_best=step == 2, keep_last=2)
    root = tmp_path / "checkpoints"
    assert sorted(p.name for p in root.iterdir()) == ["00000002", "00000005", "00000006", "best", "last"]
    assert os.readlink(root / "best") == "00000002" and os.readlink(root / "last") == "00000006"
    # Rewriting a step (a resumed run retracing it) replaces the folder's content.
    _write(tmp_path, 6, keep_last=2)
    assert torch.load(root / "00000006" / ckpt.STATE_NAME) == {"step": 6}
    _write(tmp_path, 7, keep_last=1)
    assert sorted(p.name for p in root.iterdir()) == ["00000002", "00000007", "best", "last"]


def test_best_checkpoint_tracks_the_metric(store, tmp_path, monkeypatch):
    values = [5.0, 3.0, 4.0, 1.0, float("nan"), 2.0]
    trainer = Trainer(tiny_config(store, "max_steps=6", "val_every=1", "checkpoint_every=100", "keep_last=1"),
                      tmp_path)
    seen: dict[int, dict[str, torch.Tensor]] = {}

    def scripted_validate() -> dict[str, float]:
        seen[trainer.step] = weights(trainer)
        return {"val/loss": values[trainer.step - 1]}

    monkeypatch.setattr(trainer, "validate", scripted_validate)
    trainer.fit()
    root = tmp_path / "checkpoints"
    assert os.readlink(root / "best") == "00000004"
    assert trainer.best_value == 1.0
    best = load_file(str(root / "best" / "model.safetensors"))
    assert_same_tensors({k: best[k] for k in seen[4]}, seen[4])
    assert any(not torch.equal(seen[4][k], seen[6][k]) for k in seen[4])
    # Every improvement was written when it happened (steps 1, 2, 4), then pruned to keep_last.
    assert sorted(p.name for p in root.iterdir()) == ["00000004", "00000006", "best", "last"]
    state = ckpt.load_training_state(root / "last")
    assert [h["step"] for h in state["history"]] == [1, 2, 3, 4, 5, 6] and state["best_value"] == 1.0


# --- interruption ----------------------------------------------------------------------------
def test_sigterm_writes_last_and_the_run_resumes_exactly(store, reference, tmp_path, monkeypatch):
    trainer = Trainer(tiny_config(store, "max_steps=100", "checkpoint_every=100"), tmp_path)
    update_ema = trainer._update_ema  # called once per step, right after the optimiser step

    def update_then_signal() -> None:
        update_ema()
        if trainer.step == 2:  # the step counter moves on right after this call
            signal.raise_signal(signal.SIGTERM)  # the real signal, delivered to this process

    monkeypatch.setattr(trainer, "_update_ema", update_then_signal)
    handler_before = signal.getsignal(signal.SIGTERM)
    summary = trainer.fit()
    assert summary["stopped_by"] == "signal" and summary["step"] == 3
    assert signal.getsignal(signal.SIGTERM) is handler_before
    root = tmp_path / "checkpoints"
    assert os.readlink(root / "last") == "00000003"
    resumed = Trainer(tiny_config(store, "max_steps=4"), tmp_path, resume=tmp_path)
    assert resumed.step == 3
    resumed.fit()
    assert_same_tensors(weights(resumed), reference["weights"])


def test_request_stop_and_missing_last_pointer(store, reference, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(reference["out"], run, symlinks=True)
    (run / "checkpoints" / "last").unlink()
    (run / "checkpoints" / ".tmp-6-0badc0de").mkdir()
    trainer = Trainer(tiny_config(store, "max_steps=6"), run, resume=run)
    assert trainer.step == 4
    trainer.request_stop()
    summary = trainer.fit()
    assert summary == {**summary, "step": 5, "stopped_by": "signal"}
    assert os.readlink(run / "checkpoints" / "last") == "00000005"


def test_time_budget_stops_with_a_checkpoint(store, tmp_path):
    trainer = Trainer(tiny_config(store, "max_steps=100", "time_budget_minutes=1e-5", "checkpoint_every=100"),
                      tmp_path)
    summary = trainer.fit()
    assert summary["stopped_by"] == "time_budget" and summary["step"] == 1
    assert os.readlink(tmp_path / "checkpoints" / "last") == "00000001"
    assert "val/loss" in summary  # the final step is validated


# --- configuration errors ---------------------------------------------------------------------
def test_resume_refuses_a_different_model_naming_the_fields(store, reference, tmp_path):
    with pytest.raises(ValueError) as err:
        Trainer(tiny_config(store, "model.embedding_dim=48", "model.num_points=256", "optim.lr=0.001"), tmp_path,
                resume=reference["out"])
    message = str(err.value)
    for name in ("model.embedding_dim", "model.num_points", "optim.lr"):
        assert name in message
    assert "model.image_size" not in message
    with pytest.raises(ValueError, match=r"seed: checkpoint 0 vs given 1"):
        Trainer(tiny_config(store, "seed=1"), tmp_path, resume=reference["out"])


def test_resume_takes_run_control_fields_from_the_given_config(store, reference, tmp_path):
    trainer = Trainer(tiny_config(store, "max_steps=9", "log_every=3", "data.num_workers=1"), tmp_path,
                      resume=reference["out"])
    assert (trainer.config.max_steps, trainer.config.log_every, trainer.config.data.num_workers) == (9, 3, 1)


def test_bad_configs_raise_clear_errors(store):
    with pytest.raises(ValueError, match="unknown preset 'nope'; available: " + ", ".join(preset_names())):
        load_preset("nope")
    with pytest.raises(ValueError, match=r"unknown field 'model.embeding_dim'.*embedding_dim"):
        apply_overrides(load_preset("smoke"), ["model.embeding_dim=3"])
    with pytest.raises(ValueError, match=r"unknown field 'optim.learning_rate'; OptimConfig has: .*lr"):
        apply_overrides(load_preset("smoke"), ["optim.learning_rate=3"])
    with pytest.raises(ValueError, match="unknown config section 'train'"):
        apply_overrides(load_preset("smoke"), ["train.lr=3"])
    with pytest.raises(ValueError, match="must look like section.field=value"):
        apply_overrides(load_preset("smoke"), ["optim.lr"])
    with pytest.raises(ValueError, match=r"data.cameras='front': expected .*JSON list"):
        apply_overrides(load_preset("smoke"), ["data.cameras=front"])
    with pytest.raises(ValueError, match="model.horizon must be 1"):
        apply_overrides(load_preset("smoke"), ["model.horizon=4"])
    with pytest.raises(ValueError, match="feature_cache needs data.augment_rescale=false"):
        apply_overrides(load_preset("smoke"), ["feature_cache=auto", "data.augment_rescale=true"])
    with pytest.raises(ValueError, match="best_metric 'val/openness_accuracy' is not a lower-is-better"):
        apply_overrides(load_preset("smoke"), ["best_metric=val/openness_accuracy"])
    with pytest.raises(ValueError, match="needs val_sample_actions=true"):
        apply_overrides(load_preset("smoke"), ["val_sample_actions=false"])
    with pytest.raises(ValueError, match="unknown TrainConfig field"):
        TrainConfig.from_dict({"max_step": 3})
    with pytest.raises(ValueError, match=r"optim.min_lr_ratio must be in \[0, 1\]"):
        apply_overrides(load_preset("smoke"), ["optim.min_lr_ratio=1.5"])
    with pytest.raises(ValueError, match="optim.ema_warmup must be true or false"):
        OptimConfig(ema_warmup="yes")
    with pytest.raises(ValueError, match=r"model.num_cameras=2"):
        Trainer(tiny_config(store, "model.num_cameras=2"), store.parent / "never")
    with pytest.raises(ValueError, match="data.store is not set"):
        Trainer(load_preset("smoke"), store.parent / "never")


def test_precision_auto_resolves_by_the_cpu_and_the_summary_says_which(store, tmp_path, monkeypatch):
    from patchalign import precision

    for native, expected in ((False, "fp32"), (True, "bf16")):
        monkeypatch.setattr(precision, "cpu_has_native_bf16", lambda native=native: native)
        trainer = Trainer(tiny_config(store, "precision=\"auto\"", "max_steps=1", "device=\"cpu\""), tmp_path / expected)
        assert trainer.precision == expected
        with trainer._autocast():
            assert torch.is_autocast_enabled("cpu") == (expected == "bf16")
        if expected == "fp32":  # (a bf16 step is slow on CPUs without native bf16: resolution suffices)
            assert trainer.fit()["precision"] == "fp32"


def test_presets_load_and_match_the_paper_where_they_claim_to():
    for name in preset_names():
        load_preset(name)
    paper = load_preset("rlbench_single_view")
    assert (paper.optim.optimizer, paper.optim.lr, paper.optim.batch_size) == ("adam", 1e-4, 160)
    assert (paper.model.embedding_dim, paper.model.num_train_timesteps, paper.model.num_history) == (120, 100, 3)
    assert paper.data.mode == "keypose" and paper.data.cameras == ["front"] and paper.data.augment_rescale
    assert paper.optim.schedule == "constant" and paper.optim.warmup_steps == 0  # off, as in the paper
    calvin = load_preset("calvin")
    assert (calvin.model.embedding_dim, calvin.model.num_train_timesteps, calvin.data.mode) == (192, 25, "trajectory")


# --- data faults -----------------------------------------------------------------------------
def test_corrupt_episode_fails_naming_it_or_is_skipped_when_asked(tmp_path, caplog):
    store = tmp_path / "store"
    make_store(store, episodes=5)
    broken = store / "episodes" / "ep_000002"
    (broken / "rgb" / "zarr.json").unlink()
    with pytest.raises(CorruptEpisodeError, match=str(broken)):
        Trainer(tiny_config(store), tmp_path / "run")
    with caplog.at_level(logging.WARNING, logger="patchalign"):
        trainer = Trainer(tiny_config(store, "data.skip_corrupt=true"), tmp_path / "run")
    assert len(trainer.store) == 4
    assert any("skipping 1 corrupt episode" in r.getMessage() and str(broken) in r.getMessage()
               for r in caplog.records)


def test_non_finite_loss_fails_naming_the_samples(store, tmp_path, monkeypatch):
    trainer = Trainer(tiny_config(store), tmp_path)
    monkeypatch.setattr(trainer.policy, "compute_losses",
                        lambda batch: {"loss": torch.tensor(float("nan"), requires_grad=True)})
    with pytest.raises(FloatingPointError, match=r"non-finite training loss nan at step 0.*\(episode, frame\)"):
        trainer.fit()


# --- the command line ------------------------------------------------------------------------
@pytest.mark.slow
def test_cli_smoke_end_to_end_resume_and_overrides(tmp_path, capsys):
    from patchalign.cli import main

    out = tmp_path / "run"
    # (How long the smoke preset takes is a benchmark's business, not a test's: it failed here
    # under a load of 4 only.)
    assert main(["train", "--preset", "smoke", "--out", str(out), "--set", "model.embedding_dim=32",
                 "--set", "progress=false"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["step"] == 20 and math.isfinite(summary["val/position_error_cm"])
    root = out / "checkpoints"
    assert os.readlink(root / "last") == "00000020" and (root / "best").is_symlink()
    assert ckpt.read_checkpoint_config(root / "last")["config"]["embedding_dim"] == 32
    assert list((out / "tensorboard").glob("events.out.tfevents.*"))
    logged = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert {"train/loss", "train/lr", "train/samples_per_s"} <= set(logged[0])
    assert any("val/rotation_error_deg" in row for row in logged)
    # --resume without --preset continues with the checkpoint's own configuration.
    assert main(["train", "--resume", str(out), "--max-steps", "22", "--set", "progress=false"]) == 0
    assert json.loads(capsys.readouterr().out)["step"] == 22
    assert os.readlink(root / "last") == "00000022"
    # A resume whose configuration differs is refused with a one-line error (exit 2).
    assert main(["train", "--preset", "smoke", "--resume", str(out), "--max-steps", "24"]) == 2
    assert "model.embedding_dim: checkpoint 32 vs given 48" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_sigterm_stops_with_a_checkpoint(tmp_path):
    out = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    args = [sys.executable, "-m", "patchalign", "train", "--preset", "smoke", "--out", str(out),
            "--max-steps", "100000", "--set", "checkpoint_every=100000", "--set", "val_every=100000",
            "--set", "progress=false", *[f"--set={o}" for o in TINY[:6]]]
    proc = subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            metrics = out / "metrics.jsonl"
            if metrics.is_file() and len(metrics.read_text().splitlines()) >= 2:
                break
            time.sleep(0.2)
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr[-2000:]
    summary = json.loads(stdout[stdout.index("{"):])
    assert summary["stopped_by"] == "signal" and summary["step"] >= 2
    last = out / "checkpoints" / "last"
    assert int(os.readlink(last)) == summary["step"]
    assert ckpt.load_training_state(last)["step"] == summary["step"]


def test_train_configs_saved_under_a_renamed_model_field_still_load():
    from patchalign.train.config import TrainConfig, load_preset

    data = load_preset("smoke").to_dict()
    data["model"]["ddim_timestep_spacing"] = data["model"].pop("timestep_spacing")
    assert TrainConfig.from_dict(data).model.timestep_spacing == load_preset("smoke").model.timestep_spacing
