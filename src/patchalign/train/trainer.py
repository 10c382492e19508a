"""The training loop: data, optimisation, validation, checkpoints, logging, DDP.

Reproducibility is designed in rather than hoped for:

- the sample order is an :class:`~patchalign.data.EpochSampler` (a permutation per epoch drawn
  from (seed, epoch)), restored on resume from the number of samples consumed;
- every random draw of a training sample (augmentation scale, point subset, diffusion step,
  noise) comes from a seed derived from (run seed, step, micro-batch, episode, frame), so a
  sample's loss does not depend on the process or the batch it lands in. Hence training N
  steps in one go, or N/2 + resume + N/2, gives bit-identical weights on CPU, and a
  2-process DDP run equals a 1-process run with the same global batch (to float tolerance).

Global batch = ``optim.batch_size`` (per process) × processes × ``optim.grad_accumulation``.
Only rank 0 logs, validates and writes checkpoints; a stop request (signal, time budget) is
agreed by all ranks so they leave the loop at the same step.

Resuming (``Trainer(config, out, resume=run_or_checkpoint)``) continues the checkpoint's own
configuration: only run-control fields (:data:`RESUME_RUN_FIELDS`: step budget, logging,
validation and checkpoint cadence, device, precision...) and ``data.store`` / ``num_workers`` /
``skip_corrupt`` are taken from ``config``; any other difference is refused, naming the fields.

With EMA on, validation and ``model.safetensors`` use the EMA weights (the ones to deploy, so
``checkpoints/best`` is the best EMA model); the raw weights the optimiser continues from are in
the training state. The EMA decay warms up (:func:`ema_decay_at`, ``optim.ema_warmup``) with the
optimiser step count, so a resumed run averages as an uninterrupted one.

Validation sets every sampled-action error beside the same error of trivial predictors (hold
still, constant velocity) on the same samples: ``val/<predictor>/<metric>`` and
``val/beats_<predictor>``, in ``metrics.jsonl``, the history and the summary ``fit`` returns.
"""

from __future__ import annotations

import contextlib
import inspect
import json
import logging
import math
import os
import random
import signal
import socket
import time
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch
import torch.distributed as dist

from patchalign.atomic import write_json_atomic
from patchalign.data import EpisodeDataset, EpisodeStore, EpochSampler, collate_samples, split_episodes
from patchalign.train.feature_cache import sampler_config_for
from patchalign.data.augment import rescale_rgb_pcd, translate_poses, translation_offsets
from patchalign.data.episode import REGION_FLOOR_KEY
from patchalign.data.sampler import region_floor_of
from patchalign.configuration import WEIGHTS_NAME
from patchalign.errors import InvalidInputError, UnavailableError
from patchalign.locks import LockHeld, exclusive_lock
from patchalign.policy.modeling import PatchAlignPolicy
from patchalign.host_memory import retain_freed_memory
from patchalign.precision import autocast, resolve_precision
from patchalign.train import checkpoint as ckpt
from patchalign.train.config import OptimConfig, TrainConfig
from patchalign.train.schedule_peers import publish_plan, shared_schedule_end
from patchalign.train.metrics import (
    MetricLogger,
    beats_trivial_flags,
    position_rotation_openness_errors,
    trivial_predictions,
)

log = logging.getLogger(__name__)


def sample_seed(*parts: int) -> int:
    """A 63-bit seed from integers (numpy's SeedSequence hashing: well mixed, platform-stable)."""
    return int(np.random.SeedSequence([int(p) & 0xFFFFFFFF for p in parts]).generate_state(2, np.uint64)[0] >> 1)


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    if name == "auto":
        return torch.device(f"cuda:{local_rank}") if torch.cuda.is_available() else torch.device("cpu")
    return torch.device(name)


class _Stop:
    """Turns SIGINT/SIGTERM into a flag the loop checks, so ``last`` is always written."""

    def __init__(self) -> None:
        self.requested = False
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> "_Stop":
        self._previous = {}
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._previous[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread: rely on the caller
                pass
        return self

    def _handle(self, signum, frame) -> None:
        if self.requested:  # a second signal: give up at once
            raise KeyboardInterrupt
        log.warning("signal %d received: finishing this step and writing checkpoints/last", signum)
        self.requested = True

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def lr_factor(step: int, optim: OptimConfig, max_steps: int) -> float:
    """Learning-rate multiplier of optimiser step ``step`` (0-based; ``LambdaLR``'s argument).

    Linear warm-up ``(step + 1) / warmup_steps`` over the first ``warmup_steps`` steps (either
    schedule), then 1 (``constant``) or a cosine from 1 at ``warmup_steps`` towards
    ``min_lr_ratio`` at ``max_steps`` (``cosine``).
    """
    if optim.warmup_steps and step < optim.warmup_steps:
        return (step + 1) / optim.warmup_steps
    if optim.schedule == "cosine":
        span = max(1, max_steps - optim.warmup_steps)
        progress = min(1.0, (step - optim.warmup_steps) / span)
        return optim.min_lr_ratio + (1 - optim.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress))
    return 1.0


# schedule_horizon="budget": plan once the warm-up is over (and at least this many steps are
# timed), then again at every validation, from the seconds per step of this call so far.
MIN_TIMED_STEPS = 20
# The plan's share of the budget left: load varies, and the run's final validation and
# checkpoint come after its last step.
PLAN_MARGIN = 0.97


def planned_schedule_end(step: int, seconds_per_step: float, budget_left_s: float, max_steps: int,
                         margin: float = PLAN_MARGIN) -> int:
    """The step where a budgeted run's schedule (and the run) ends: ``step`` plus the steps
    that fit ``margin * budget_left_s`` at ``seconds_per_step``, within ``[step + 1, max_steps]``."""
    if seconds_per_step <= 0 or not math.isfinite(seconds_per_step):
        raise ValueError(f"seconds_per_step must be a positive number, got {seconds_per_step}")
    fits = int(max(0.0, margin * budget_left_s) // seconds_per_step)
    return max(step + 1, min(max_steps, step + fits))


def optimizer_kernels(device: torch.device) -> dict[str, bool | None]:
    """How Adam runs its update: the fused kernel (one pass over each parameter for all update
    terms) where torch has one, else foreach (one multi-tensor kernel per term). torch's own
    default on a CPU is the per-parameter Python loop, mostly dispatch overhead at ~150
    tensors (docs/experiments/speed-metaworld-train-throughput.md); all three give the same
    update to float rounding."""
    if device.type in ("cpu", "cuda"):
        return {"fused": True, "foreach": None}
    return {"fused": None, "foreach": True}


def ema_decay_at(update: int, decay: float, warmup: bool) -> float:
    """EMA decay of the ``update``-th EMA update (1-based).

    With ``warmup``, ``min(decay, (1 + n) / (10 + n))`` (the warm-up of diffusion-policy
    codebases): the first averages forget the random initialisation quickly instead of
    carrying it for ~1 / (1 - decay) updates.
    """
    if update < 1:
        raise ValueError(f"EMA updates count from 1, got {update}")
    return min(decay, (1 + update) / (10 + update)) if warmup else decay


def _memoize_frozen_fingerprint(policy: PatchAlignPolicy) -> None:
    """Compute the frozen encoders' fingerprint once per run instead of once per checkpoint.

    ``save_pretrained`` hashes every frozen weight (~100M values, seconds on a CPU) each time;
    those weights never change during training, so the first value stays right.
    """
    compute = policy.frozen_fingerprint
    cached: list[str] = []

    def frozen_fingerprint() -> str:
        if not cached:
            cached.append(compute())
        return cached[0]

    policy.frozen_fingerprint = frozen_fingerprint  # instance attribute: this policy only


class Trainer:
    """Train a :class:`PatchAlignPolicy` as described by a :class:`TrainConfig`.

    Args:
        config: the run's configuration (``data.store`` must be set).
        out_dir: run folder (``checkpoints/``, ``tensorboard/``, ``train_config.json``).
        resume: a run folder or a checkpoint folder to continue from.
    """

    def __init__(self, config: TrainConfig, out_dir: str | os.PathLike, *, resume: str | os.PathLike | None = None):
        self.out_dir = Path(out_dir)
        self.resume_from = ckpt.resolve_checkpoint(resume) if resume else None
        if self.resume_from is not None:
            config = _config_for_resume(config, self.resume_from)
        self.config = config
        if not config.data.store:
            raise InvalidInputError("data.store is not set: pass --data STORE")
        self.world_size = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        self.device = resolve_device(config.device, self.local_rank)
        # "auto" becomes fp32 or bf16 here, by what this device multiplies natively.
        self.precision = resolve_precision(config.precision, self.device)
        if self.device.type == "cpu":
            retain_freed_memory()  # the same numbers, fewer page faults per step (host_memory)
        if config.num_threads:
            torch.set_num_threads(config.num_threads)
        if self.world_size > 1 and not dist.is_initialized():
            dist.init_process_group(backend="nccl" if self.device.type == "cuda" else "gloo")
        self.is_main = self.rank == 0
        self._stop = _Stop()
        torch.manual_seed(config.seed)
        # The cosine's end: max_steps, or where the budget plan puts it (schedule_horizon="budget").
        self.schedule_end = config.max_steps
        self._build_data()
        self._build_model()
        self.step = 0
        self.samples_consumed = 0
        self.train_seconds = 0.0  # wall time in the training loop, over all calls (the budget's clock)
        self.best_value = math.inf
        self.history: list[dict[str, float]] = []
        if self.resume_from is not None:
            self._load_state(self.resume_from)

    # --- construction -------------------------------------------------------------------
    def _build_data(self) -> None:
        cfg = self.config
        self.store = EpisodeStore.open(cfg.data.store, on_corrupt="skip" if cfg.data.skip_corrupt else "raise")
        if getattr(self.store, "skipped", None):
            log.warning("skipping %d corrupt episode(s): %s", len(self.store.skipped),
                        [str(s) for s in self.store.skipped])
        if len(self.store) == 0:
            raise InvalidInputError(f"store {cfg.data.store} holds no episodes")
        train_ids, val_ids = split_episodes(self.store, cfg.data.val_fraction, cfg.data.split_seed)
        sampler_cfg = sampler_config_for(cfg)
        self.train_set = EpisodeDataset(self.store, sampler_cfg, train_ids)
        self.val_set = EpisodeDataset(self.store, sampler_cfg, val_ids) if val_ids else None
        if len(self.train_set) == 0:
            raise InvalidInputError("the training split has no samples")
        if cfg.model.region_floor_from_observation and self.is_main:
            unrecorded = [i for i in range(len(self.store)) if math.isnan(region_floor_of(self.store.episode_meta(i)))]
            if unrecorded:
                # Training then cuts these at region_min_z while an evaluation's observations may
                # bring their task's own floor: the two would see different point branches.
                log.warning("model.region_floor_from_observation is on but %d of %d episodes record no support "
                            "height (%s); they fall back to region_min_z=%s. Re-collect the store to record it.",
                            len(unrecorded), len(self.store), REGION_FLOOR_KEY, cfg.model.region_min_z)
        ncam = self.train_set[0]["rgb"].shape[0]
        if ncam != cfg.model.num_cameras:
            raise InvalidInputError(
                f"the data gives {ncam} camera(s) per sample but model.num_cameras={cfg.model.num_cameras}; "
                f"set data.cameras or model.num_cameras"
            )
        self.order = EpochSampler(len(self.train_set), seed=cfg.seed, rank=self.rank, world_size=self.world_size,
                                  drop_last=self.world_size > 1)
        self.feature_cache = None
        if cfg.feature_cache != "off":
            from patchalign.train.feature_cache import FeatureCache

            folder = None if cfg.feature_cache == "auto" else cfg.feature_cache
            build = dict(folder=folder, device=self.device, dtype=cfg.feature_cache_dtype, progress=cfg.progress)
            if self.is_main:  # rank 0 builds; the others wait, then open what it wrote
                self.feature_cache = FeatureCache.for_training(self.store, sampler_cfg, cfg.model, **build)
            if self.world_size > 1:
                dist.barrier()
            if not self.is_main:
                self.feature_cache = FeatureCache.for_training(self.store, sampler_cfg, cfg.model, build=False, **build)
        self.region_cache = None
        if cfg.region_cache != "off" and cfg.model.uses_regions:
            from patchalign.train.region_cache import RegionCache

            build = dict(folder=None if cfg.region_cache == "auto" else cfg.region_cache, draws=cfg.region_cache_draws)
            if self.is_main:
                self.region_cache = RegionCache.for_training(self.store, sampler_cfg, cfg.model, **build)
            if self.world_size > 1:
                dist.barrier()
            if not self.is_main:
                self.region_cache = RegionCache.for_training(self.store, sampler_cfg, cfg.model, build=False, **build)

    def _build_model(self) -> None:
        cfg = self.config
        self.policy = PatchAlignPolicy(cfg.model).to(self.device)
        _memoize_frozen_fingerprint(self.policy)
        if cfg.compile:
            # dynamic=None: the last batch of an epoch may be smaller; let dynamo decide.
            self.policy.compile_parts(("denoise", "encode_context"), dynamic=None)
        self.model: torch.nn.Module = self.policy
        if self.world_size > 1:
            # Every buffer is a frozen constant (CLIP BatchNorm statistics, workspace bounds), equal
            # on all ranks by construction: broadcasting them before each forward is pure cost.
            ddp = torch.nn.parallel.DistributedDataParallel
            no_buffer_sync = ({"forward_sync_buffers": False}
                              if "forward_sync_buffers" in inspect.signature(ddp.__init__).parameters
                              else {"broadcast_buffers": False})
            self.model = ddp(self.policy, device_ids=[self.device.index] if self.device.type == "cuda" else None,
                             **no_buffer_sync)
        params = self.policy.trainable_parameters()
        opt_cls = torch.optim.AdamW if cfg.optim.optimizer == "adamw" else torch.optim.Adam
        self.optimizer = opt_cls(params, lr=cfg.optim.lr, betas=cfg.optim.betas, weight_decay=cfg.optim.weight_decay,
                                 **optimizer_kernels(self.device))
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, self._lr_factor)
        self.ema = None
        if cfg.optim.ema:
            self.ema = {n: p.detach().clone() for n, p in self.policy.named_parameters() if p.requires_grad}

    @property
    def ema_updates(self) -> int:
        """EMA updates so far (the warm-up's n): one per optimiser step, EMA being on from step 0
        (resuming cannot switch it)."""
        return self.step if self.ema is not None else 0

    def _lr_factor(self, step: int) -> float:
        return lr_factor(step, self.config.optim, self.schedule_end)

    # --- batches ------------------------------------------------------------------------
    def _batches(self) -> Iterator[dict[str, Any]]:
        """Collated training batches in the sampler's order (optionally via worker processes)."""
        size = self.config.optim.batch_size
        indices = iter(self.order)
        if self.config.data.num_workers == 0:
            while True:
                yield collate_samples([self.train_set[next(indices)] for _ in range(size)])
        batch_indices = (list(next(indices) for _ in range(size)) for _ in iter(int, 1))
        loader = torch.utils.data.DataLoader(
            self.train_set, batch_sampler=batch_indices, num_workers=self.config.data.num_workers,
            collate_fn=collate_samples, persistent_workers=True,
        )
        yield from loader

    def _prepare(self, batch: dict[str, Any], step: int, micro: int, *, train: bool) -> dict[str, Any]:
        """Seeds, augmentation, cached features; move to the device."""
        cfg = self.config
        seeds = [sample_seed(cfg.seed, step, micro, e, f) for e, f in zip(batch["episode"], batch["frame"])]
        if train and cfg.data.augment_rescale:
            low, high = cfg.data.rescale_range
            scales = [low + (high - low) * np.random.default_rng(s).random() for s in seeds]
            batch["rgb"], batch["pcd"] = rescale_rgb_pcd(batch["rgb"], batch["pcd"], scales)
        if train and any(cfg.data.augment_translate):
            offsets = translation_offsets([sample_seed(s, 0x7A5) for s in seeds], cfg.data.augment_translate)
            batch = translate_poses(batch, offsets)
        if self.feature_cache is not None:
            batch["backbone_features"] = self.feature_cache.lookup(batch["episode"], batch["frame"])
        if train and self.region_cache is not None:
            from patchalign.train.region_cache import draw_seed

            # The sample's subset is one of the frame's fixed draws; the cache holds its groups,
            # and subset_seeds says which draw it is (the live computation would use them).
            draws = [sample_seed(s, 0xD7A) % self.region_cache.draws for s in seeds]
            batch.update(self.region_cache.lookup(batch["episode"], batch["frame"], draws))
            batch["subset_seeds"] = torch.tensor([draw_seed(int(e), int(f), d) for e, f, d in
                                                  zip(batch["episode"], batch["frame"], draws)], dtype=torch.int64)
        batch["sample_seeds"] = torch.tensor(seeds, dtype=torch.int64)
        out = {}
        for key, value in batch.items():
            if isinstance(value, torch.Tensor):
                value = value.to(self.device, non_blocking=True)
            elif isinstance(value, dict):
                value = {k: v.to(self.device, non_blocking=True) for k, v in value.items()}
            out[key] = value
        return out

    def _autocast(self):
        return autocast(self.precision, self.device)

    # --- the loop -----------------------------------------------------------------------
    def request_stop(self) -> None:
        """Ask :meth:`fit` to stop after the current step (and write ``checkpoints/last``),
        as SIGINT/SIGTERM do."""
        self._stop.requested = True

    def _agree_to_stop(self, out_of_time: bool) -> tuple[bool, bool]:
        """(stop requested, out of time) agreed by all ranks: one rank stopping alone would
        leave the others waiting forever in the next gradient all-reduce."""
        flags = (self._stop.requested, out_of_time)
        if self.world_size > 1:
            t = torch.tensor([float(f) for f in flags], device=self.device)
            dist.all_reduce(t, op=dist.ReduceOp.MAX)
            flags = (bool(t[0]), bool(t[1]))
        return flags

    def train_step(self, batches: Iterator[dict[str, Any]]) -> tuple[dict[str, float], float | None]:
        """One optimiser step over ``grad_accumulation`` micro-batches.

        Returns the loss terms averaged over the micro-batches and the gradient norm before
        clipping (``None`` when clipping is off).
        """
        cfg = self.config
        accum = cfg.optim.grad_accumulation
        self.model.train()
        torch.manual_seed(sample_seed(cfg.seed, self.step, 0xD0))  # any unseeded draw (dropout)
        terms_sum: dict[str, float] = {}
        for micro in range(accum):
            batch = self._prepare(next(batches), self.step, micro, train=True)
            sync = micro == accum - 1 or self.world_size == 1
            no_sync = contextlib.nullcontext() if sync else self.model.no_sync()
            with no_sync, self._autocast():
                terms = self.model(batch)
                loss = terms["loss"]
                if not torch.isfinite(loss.detach()):
                    where = list(zip(batch["episode"].tolist(), batch["frame"].tolist()))
                    raise FloatingPointError(
                        f"non-finite training loss {float(loss.detach())} at step {self.step} (micro-batch {micro}); "
                        f"samples (episode, frame): {where}"
                    )
                (loss / accum).backward()
            for k, v in terms.items():
                terms_sum[k] = terms_sum.get(k, 0.0) + float(v.detach()) / accum
        grad_norm = None
        if cfg.optim.grad_clip > 0:
            grad_norm = float(torch.nn.utils.clip_grad_norm_(self.policy.trainable_parameters(), cfg.optim.grad_clip))
        self.optimizer.step()
        self.scheduler.step()
        self.optimizer.zero_grad(set_to_none=True)
        self._update_ema()
        self.step += 1
        self.samples_consumed += cfg.optim.batch_size * self.world_size * accum
        return terms_sum, grad_norm

    def fit(self) -> dict[str, Any]:
        """Train until ``max_steps``, the time budget or a stop request (SIGINT/SIGTERM).

        The time budget counts the training time of earlier calls too (it is saved with each
        checkpoint), so an interrupted run that resumes gets what was left of it. The run folder
        takes one trainer at a time: a second process training into it is refused.

        With ``schedule_horizon="budget"`` the run ends where the budget plan puts the end of
        its learning-rate schedule (:meth:`_plan_schedule`).

        Returns a summary: ``step``, ``stopped_by`` (``max_steps`` | ``planned_steps`` |
        ``time_budget`` | ``signal``), ``schedule_end`` and the last validation metrics.
        """
        if not self.is_main:
            return self._fit()
        holder = f"pid {os.getpid()} on {socket.gethostname()}"
        try:
            with exclusive_lock(self.out_dir / RUN_LOCK_NAME, blocking=False, holder=holder):
                return self._fit()
        except LockHeld as held:
            raise UnavailableError(f"another process is training into {self.out_dir} ({held}); wait for it to "
                                   f"finish or train into another folder") from None

    def _fit(self) -> dict[str, Any]:
        cfg = self.config
        metrics = MetricLogger(self.out_dir, cfg, enabled=self.is_main)
        if self.is_main:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            cfg.save(self.out_dir / ckpt.RUN_CONFIG_NAME)
        self.order.load_state_dict(self.order.state_after(self.samples_consumed // self.world_size))
        batches = self._batches()
        global_batch = cfg.optim.batch_size * self.world_size * cfg.optim.grad_accumulation
        if self.is_main:
            log.info("global batch %d = %d per process x %d process(es) x %d accumulation; steps %d -> %d; "
                     "precision %s (configured %s)", global_batch, cfg.optim.batch_size, self.world_size,
                     cfg.optim.grad_accumulation, self.step, cfg.max_steps, self.precision, cfg.precision)
        started, budget, earlier = time.monotonic(), cfg.time_budget_minutes * 60, self.train_seconds
        progress = metrics.progress(cfg.max_steps, self.step) if cfg.progress else None
        stopped_by = "max_steps"
        last_val: dict[str, float] = {}
        timed_from: tuple[int, float] | None = None  # (step, train seconds) after this call's first step
        first_plan = max(cfg.optim.warmup_steps, MIN_TIMED_STEPS)  # budget plans: here, then at validations
        with self._stop:
            while self.step < self.schedule_end:
                tic = time.perf_counter()
                terms, grad_norm = self.train_step(batches)
                dt = time.perf_counter() - tic
                if self.is_main and (self.step % cfg.log_every == 0 or self.step == 1):
                    scalars = {f"train/{k}": v for k, v in terms.items()}
                    scalars["train/lr"] = self.scheduler.get_last_lr()[0]
                    scalars["train/samples_per_s"] = global_batch / dt
                    scalars["train/step_time_s"] = dt
                    if grad_norm is not None:
                        scalars["train/grad_norm"] = grad_norm
                    metrics.log(scalars, self.step)
                if progress is not None:
                    progress.update(1)
                    progress.set_postfix(loss=f"{terms['loss']:.3f}", sps=f"{global_batch / dt:.1f}")
                self.train_seconds = earlier + time.monotonic() - started
                if timed_from is None:
                    timed_from = (self.step, self.train_seconds)  # the first step carries one-time costs
                stop, out_of_time = self._agree_to_stop(budget > 0 and self.train_seconds >= budget)
                finishing = self.step >= self.schedule_end or out_of_time or stop
                validating = self.step % cfg.val_every == 0 or finishing
                if cfg.schedule_horizon == "budget" and not finishing and (
                        self.step == first_plan or (validating and self.step > first_plan)):
                    self._plan_schedule(timed_from, budget)
                is_best = False
                if validating and self.is_main:  # only rank 0 uses the result (logs, best checkpoint)
                    last_val = self.validate()
                    metrics.log(last_val, self.step)
                    self.history.append({"step": self.step, **last_val})
                    is_best = self._is_best(last_val)
                if self.step % cfg.checkpoint_every == 0 or finishing or is_best:
                    self.save_checkpoint(mark_best=is_best)
                if stop:
                    stopped_by = "signal"
                    break
                if out_of_time:
                    stopped_by = "time_budget"
                    break
        if stopped_by == "max_steps" and self.schedule_end < cfg.max_steps:
            stopped_by = "planned_steps"
        if stopped_by != "signal" and cfg.schedule_peers and self.is_main:
            # A finished run's steps bind the group: a peer whose plan rises later (this run's
            # core is free now) or that trains after this one ends at the same step.
            publish_plan(Path(cfg.schedule_peers), self.out_dir, self.step)
        if progress is not None:
            progress.close()
        metrics.close()
        if self.world_size > 1:
            dist.barrier()
        summary = {"step": self.step, "stopped_by": stopped_by, "schedule_end": self.schedule_end,
                   "precision": self.precision, **last_val}
        log.info("training stopped at step %d (%s)", self.step, stopped_by)
        return summary

    def _plan_schedule(self, timed_from: tuple[int, float], budget_s: float) -> None:
        """End the schedule where the budget left runs out at this call's seconds per step
        (validations and checkpoints included), or at a slower peer's plan (``schedule_peers``);
        all ranks agree (rank 0's plan)."""
        steps = self.step - timed_from[0]
        if steps < 1:
            return
        seconds_per_step = (self.train_seconds - timed_from[1]) / steps
        own = end = planned_schedule_end(self.step, seconds_per_step, budget_s - self.train_seconds,
                                         self.config.max_steps)
        if self.config.schedule_peers and self.is_main:
            end = shared_schedule_end(Path(self.config.schedule_peers), self.out_dir, own, self.step)
        if self.world_size > 1:
            t = torch.tensor([end], device=self.device)
            dist.broadcast(t, src=0)
            end = int(t)
        if end != self.schedule_end and self.is_main:
            log.info("schedule planned to end at step %d (%.3f s/step, %.1f min of the budget left%s)", end,
                     seconds_per_step, (budget_s - self.train_seconds) / 60,
                     f"; this run's own plan {own}, a peer's (a slower or a finished run's) is smaller"
                     if end < own else "")
        self.schedule_end = end

    def _is_best(self, values: dict[str, float]) -> bool:
        metric = self.config.best_metric
        value = values.get(metric)
        if value is None or not math.isfinite(value):
            return False
        if value < self.best_value:
            self.best_value = value
            return True
        return False

    def _update_ema(self) -> None:
        if self.ema is None:
            return
        # Called before the step count moves on: this is update number step + 1.
        decay = ema_decay_at(self.step + 1, self.config.optim.ema_decay, self.config.optim.ema_warmup)
        pairs = [(self.ema[name], param.detach()) for name, param in self.policy.named_parameters() if name in self.ema]
        with torch.no_grad():
            torch._foreach_lerp_([e for e, _ in pairs], [p for _, p in pairs], 1 - decay)

    @contextlib.contextmanager
    def _ema_weights(self):
        """Swap the EMA weights in (validation and checkpoints of EMA runs use them)."""
        if self.ema is None:
            yield
            return
        params = dict(self.policy.named_parameters())
        backup = {n: params[n].detach().clone() for n in self.ema}
        with torch.no_grad():
            for n, v in self.ema.items():
                params[n].copy_(v)
        try:
            yield
        finally:
            with torch.no_grad():
                for n, v in backup.items():
                    params[n].copy_(v)

    # --- validation ---------------------------------------------------------------------
    @torch.no_grad()
    def validate(self) -> dict[str, float]:
        """Loss terms and sampled-action errors on the held-out episodes (same samples every time).

        On the same samples, the errors of the trivial predictors (``val/<name>/<metric>`` for
        each of :data:`~patchalign.train.metrics.TRIVIAL_PREDICTORS`) and, with sampled actions,
        ``val/beats_<name>`` (1.0 when the model's position error is lower).
        """
        if self.val_set is None or len(self.val_set) == 0:
            return {}
        cfg = self.config
        size = cfg.optim.batch_size
        n_batches = math.ceil(len(self.val_set) / size)
        if cfg.val_batches:
            n_batches = min(n_batches, cfg.val_batches)
        # Spread the validation samples over the whole split, deterministically.
        picks = np.linspace(0, len(self.val_set) - 1, num=min(len(self.val_set), n_batches * size)).round().astype(int)
        totals: dict[str, float] = {}
        count = 0
        self.policy.eval()
        with self._ema_weights():
            for start in range(0, len(picks), size):
                raw = collate_samples([self.val_set[int(i)] for i in picks[start : start + size]])
                batch = self._prepare(raw, -1, 0, train=False)
                b = len(batch["instruction"])
                target = batch["action"].float()
                # prefix -> (B, L, 8) prediction: the model's (sampled) and the trivial ones.
                predictions = {f"val/{name}/": pred for name, pred in
                               trivial_predictions(batch["gripper_history"].float(), target.shape[1]).items()}
                with self._autocast():
                    terms = self.policy.compute_losses(batch)
                    values = {f"val/{k}": float(v) * b for k, v in terms.items()}
                    if cfg.val_sample_actions:
                        predictions["val/"] = self.policy.predict_action(
                            {k: v for k, v in batch.items() if k not in ("action", "sample_seeds")},
                            generator=torch.Generator(device=self.device).manual_seed(cfg.seed),
                        )
                for prefix, pred in predictions.items():
                    for k, v in position_rotation_openness_errors(pred.float(), target).items():
                        values[f"{prefix}{k}"] = float(v.sum())
                for k, v in values.items():
                    totals[k] = totals.get(k, 0.0) + v
                count += b
        self.policy.train()
        means = {k: v / count for k, v in totals.items()}
        return {**means, **beats_trivial_flags(means)}

    # --- checkpoints --------------------------------------------------------------------
    def _state(self) -> dict[str, Any]:
        return {
            "step": self.step,
            "samples_consumed": self.samples_consumed,
            "train_seconds": self.train_seconds,
            "schedule_end": self.schedule_end,
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "ema": self.ema,
            "ema_updates": self.ema_updates,  # a record for readers; resuming derives it from step
            "best_value": self.best_value,
            "history": self.history,
            "sampler": self.order.state_after(self.samples_consumed // self.world_size),
            "rng": {
                "python": random.getstate(),
                "numpy": np.random.get_state(),
                "torch": torch.get_rng_state(),
                "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
            },
            "world_size": self.world_size,
            # With EMA, model.safetensors holds the EMA weights (the ones validated and deployed);
            # the raw weights the optimiser continues from live here.
            "raw_weights": (None if self.ema is None else
                            {k: v.detach().cpu().clone() for k, v in self.policy.trainable_state_dict().items()}),
        }

    def save_checkpoint(self, *, mark_best: bool = False) -> Path | None:
        """Write ``checkpoints/<step>`` (and move ``last``, and ``best`` if ``mark_best``); rank 0 only."""
        if not self.is_main:
            return None

        def save_model(folder: Path) -> None:
            with self._ema_weights():
                self.policy.save_pretrained(folder)

        return ckpt.write_checkpoint(
            self.out_dir, self.step, save_model=save_model,
            train_config=self.config.to_dict(), state=self._state(), mark_best=mark_best,
            keep_last=self.config.keep_last,
        )

    def _load_state(self, folder: Path) -> None:
        from safetensors.torch import load_file

        weights = load_file(str(folder / WEIGHTS_NAME), device=str(self.device))
        missing, unexpected = self.policy.load_state_dict(weights, strict=False)
        missing = [k for k in missing if not k.startswith(("vision.backbone.", "language."))]
        if missing or unexpected:
            raise InvalidInputError(f"checkpoint {folder} does not fit the model: missing {missing[:8]}, unexpected "
                                    f"{unexpected[:8]}")
        state = ckpt.load_training_state(folder, map_location=self.device)
        if state.get("raw_weights") is not None:  # an EMA run: the optimiser's weights
            self.policy.load_state_dict(state["raw_weights"], strict=False)
        if state.get("world_size", 1) != self.world_size:
            log.warning("resuming a %d-process run with %d processes: the sample order changes",
                        state.get("world_size", 1), self.world_size)
        self.optimizer.load_state_dict(state["optimizer"])
        for group in self.optimizer.param_groups:  # the saved groups carry the kernels of their run
            group.update(optimizer_kernels(self.device))
        self.scheduler.load_state_dict(state["scheduler"])
        if state.get("ema") is not None:
            self.ema = {k: v.to(self.device) for k, v in state["ema"].items()}
        self.step = int(state["step"])
        self.samples_consumed = int(state["samples_consumed"])
        self.train_seconds = float(state.get("train_seconds", 0.0))  # absent before the budget was kept
        if self.config.schedule_horizon == "budget":  # the plan so far (max_steps may have changed)
            self.schedule_end = min(int(state.get("schedule_end", self.config.max_steps)), self.config.max_steps)
        self.best_value = float(state.get("best_value", math.inf))
        self.history = list(state.get("history", []))
        rng = state["rng"]
        random.setstate(rng["python"])
        np.random.set_state(rng["numpy"])
        torch.set_rng_state(rng["torch"].cpu())
        if rng.get("cuda") is not None and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(rng["cuda"])
        log.info("resumed from %s at step %d", folder, self.step)


# Fields a resumed run takes from the configuration it is given (they control how long and how
# visibly it runs, or how fast, not what it learns); every other field must equal the checkpoint's.
RESUME_RUN_FIELDS = ("max_steps", "time_budget_minutes", "log_every", "val_every", "val_batches",
                     "val_sample_actions", "checkpoint_every", "keep_last", "progress", "wandb", "device",
                     "num_threads", "precision", "compile", "feature_cache", "feature_cache_dtype")
RESUME_DATA_FIELDS = ("store", "num_workers", "skip_corrupt")
# Run fields that change the arithmetic: allowed, but the continuation is no longer bit-identical.
_NUMERIC_RUN_FIELDS = ("precision", "feature_cache_dtype", "compile")


SUMMARY_NAME = "train_summary.json"
# Held by the trainer of a run folder while it trains (its content names the holder).
RUN_LOCK_NAME = ".train.lock"


def fit_once(config: TrainConfig, run_dir: str | os.PathLike) -> dict[str, Any]:
    """Train ``config`` in ``run_dir`` to the end, once, across any number of calls.

    A finished run (its ``train_summary.json``) is not rerun; an interrupted one resumes from
    ``checkpoints/last``. The summary is written (atomically) only when training ended on its
    own: a run stopped by a signal (``stopped_by == "signal"``) is unfinished, and callers must
    not treat its checkpoint as final.
    """
    run_dir = Path(run_dir)
    done = run_dir / SUMMARY_NAME
    if done.is_file():
        log.info("training already finished (%s)", done)
        return json.loads(done.read_text())
    try:
        resume = ckpt.resolve_checkpoint(run_dir)
    except FileNotFoundError:
        resume = None
    summary = Trainer(config, run_dir, resume=resume).fit()
    if summary.get("stopped_by") != "signal":
        write_json_atomic(done, summary)
    return summary


def config_differences(saved: TrainConfig, given: TrainConfig) -> dict[str, tuple[Any, Any]]:
    """Fields that must match to continue ``saved``'s run but differ in ``given``:
    ``{"section.field": (saved value, given value)}``."""
    differing = {f"model.{k}": v for k, v in saved.model.diff(given.model).items() if k != "extra"}
    a, b = saved.to_dict(), given.to_dict()
    for section in ("data", "optim"):
        for k in a[section]:
            if a[section][k] != b[section][k] and not (section == "data" and k in RESUME_DATA_FIELDS):
                differing[f"{section}.{k}"] = (a[section][k], b[section][k])
    for k in a:
        if k not in ("model", "data", "optim") and k not in RESUME_RUN_FIELDS and a[k] != b[k]:
            differing[k] = (a[k], b[k])
    return differing


def _config_for_resume(config: TrainConfig, folder: Path) -> TrainConfig:
    """The checkpoint's configuration with the run-control fields of ``config``; a model, data,
    optimiser or seed setting that differs from the checkpoint's is refused, naming the fields."""
    saved = TrainConfig.from_dict(ckpt.read_checkpoint_config(folder)["train_config"])
    differing = config_differences(saved, config)
    if differing:
        lines = "; ".join(f"{k}: checkpoint {v[0]!r} vs given {v[1]!r}" for k, v in sorted(differing.items()))
        raise InvalidInputError(
            f"the configuration does not match checkpoint {folder}: {lines}. Resume with the "
            f"checkpoint's settings (only {', '.join(RESUME_RUN_FIELDS)} and data.{{"
            f"{', '.join(RESUME_DATA_FIELDS)}}} may change), or start a new run"
        )
    merged = saved.to_dict()
    for name in RESUME_RUN_FIELDS:
        merged[name] = getattr(config, name)
        if name in _NUMERIC_RUN_FIELDS and getattr(saved, name) != getattr(config, name):
            log.warning("resuming with %s=%r (checkpoint: %r): the continuation is not bit-identical",
                        name, getattr(config, name), getattr(saved, name))
    for name in RESUME_DATA_FIELDS:
        merged["data"][name] = getattr(config.data, name)
    merged["data"]["store"] = config.data.store or saved.data.store
    return TrainConfig.from_dict(merged)
