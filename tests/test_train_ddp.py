"""DistributedDataParallel on CPU (gloo, 2 processes) equals one process with the same global batch.

The two ranks run ``Trainer`` exactly as ``torchrun --nproc_per_node=2 -m patchalign train`` would
(WORLD_SIZE / RANK / LOCAL_RANK / MASTER_ADDR / MASTER_PORT in the environment), each with half
the per-process batch, and gradient accumulation on (so DDP's ``no_sync`` path is used). Per-sample
seeds make every sample's randomness independent of the rank it lands on, so the only difference
from the 1-process run is the order of float additions in the gradient average.
"""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from patchalign.data import make_synthetic_store
from patchalign.train.config import TrainConfig, apply_overrides, load_preset
from patchalign.train.trainer import Trainer

STEPS = 3
TINY = [
    "model.image_size=32", "model.num_points=128", "model.region_size=8", "model.region_dim=16",
    "model.embedding_dim=24", "model.max_instruction_tokens=8", f"max_steps={STEPS}", "log_every=1",
    "val_every=1000", "checkpoint_every=1000", "val_batches=1", "val_sample_actions=false",
    "best_metric=val/loss", "progress=false", "optim.grad_accumulation=2", "optim.grad_clip=1.0",
    "data.augment_rescale=true",
]


def config(store: Path, per_process_batch: int) -> TrainConfig:
    return apply_overrides(load_preset("smoke"), [*TINY, f"data.store={json.dumps(str(store))}",
                                                  f"optim.batch_size={per_process_batch}"])


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rank_main(rank: int, world_size: int, port: int, store: str, root: str) -> None:
    """One DDP rank (the body torchrun would run), saving its final weights for the parent."""
    torch.set_num_threads(1)
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE=str(world_size),
                      RANK=str(rank), LOCAL_RANK=str(rank))
    try:
        trainer = Trainer(config(Path(store), per_process_batch=2), Path(root) / f"run_rank{rank}")
        assert isinstance(trainer.model, torch.nn.parallel.DistributedDataParallel)
        summary = trainer.fit()
        torch.save({"weights": trainer.policy.trainable_state_dict(), "summary": summary,
                    "samples_consumed": trainer.samples_consumed}, Path(root) / f"rank{rank}.pt")
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()


@pytest.mark.slow
def test_two_gloo_processes_equal_one_process_with_the_same_global_batch(tmp_path, monkeypatch):
    store = tmp_path / "store"
    # 4 episodes of one task: 3 train (6 samples, even, so drop_last drops nothing) + 1 validation.
    make_synthetic_store(store, episodes=4, image_size=32, num_frames=6, mode="keyframe", tasks=("reach_red",))
    for name in ("WORLD_SIZE", "RANK", "LOCAL_RANK"):
        monkeypatch.delenv(name, raising=False)
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        single = Trainer(config(store, per_process_batch=4), tmp_path / "single")
        fresh = {k: v.clone() for k, v in single.policy.trainable_state_dict().items()}
        # spawn, not fork: a forked rank fails ("autograd's threading in combination with
        # fork-based multiprocessing") once any earlier test in this pytest process has started
        # autograd's worker threads, which depends on the tests that ran before. Spawned ranks
        # re-import torch and build the same seeded policy.
        mp.start_processes(_rank_main, args=(2, free_port(), str(store), str(tmp_path)), nprocs=2, join=True,
                           start_method="spawn")
        single.fit()
    finally:
        torch.set_num_threads(previous)

    ranks = [torch.load(tmp_path / f"rank{r}.pt") for r in range(2)]
    for key, value in ranks[0]["weights"].items():
        assert torch.equal(value, ranks[1]["weights"][key]), f"ranks disagree on {key}"
    assert ranks[0]["samples_consumed"] == STEPS * 2 * 2 * 2  # per process x processes x accumulation
    assert ranks[0]["summary"]["step"] == ranks[1]["summary"]["step"] == STEPS
    # Only rank 0 logs and writes checkpoints.
    assert (tmp_path / "run_rank0" / "checkpoints" / "last").is_symlink()
    assert (tmp_path / "run_rank0" / "metrics.jsonl").is_file()
    assert not (tmp_path / "run_rank1").exists() or not any((tmp_path / "run_rank1").iterdir())

    reference = single.policy.trainable_state_dict()
    assert single.samples_consumed == ranks[0]["samples_consumed"]
    for key, value in reference.items():
        torch.testing.assert_close(ranks[0]["weights"][key], value, rtol=1e-4, atol=1e-5, msg=key)
    # The tolerance is far below what training changed (Adam moves weights by ~lr = 3e-4 a step).
    assert any(not torch.allclose(fresh[k], reference[k], rtol=1e-4, atol=1e-5) for k in reference)
