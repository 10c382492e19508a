"""Training configuration: typed dataclasses, presets stored as JSON data, dotted overrides.

A run is fully described by one :class:`TrainConfig` (model, data, optimisation, run
control). Presets live in ``patchalign/configs/<name>.json`` and hold only the fields that
differ from the defaults, so ``diff`` of two presets is the difference of two setups. Any
field can be overridden with ``--set section.field=value`` (values parsed as JSON when
possible: ``--set model.embedding_dim=192``, ``--set data.cameras='["front"]'``).
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from patchalign.atomic import write_json_atomic
from patchalign.configuration import COMMENT_KEY, RENAMED_FIELDS, PolicyConfig
from patchalign.errors import InvalidInputError, read_json_input
from patchalign.precision import validate_precision

# Validation metrics where lower is better (what ``best_metric`` may name). The first four are
# loss terms; the last two need ``val_sample_actions``.
LOSS_METRICS = ("val/loss", "val/position", "val/rotation", "val/openness")
ACTION_METRICS = ("val/position_error_cm", "val/rotation_error_deg")


@dataclass
class DataConfig:
    """Which samples the policy sees."""

    store: str | None = None
    """Path of the episode store (``patchalign.data.EpisodeStore``)."""
    mode: str = "keypose"
    """``keypose`` (next keyframe) or ``trajectory`` (next L poses)."""
    cameras: list[str] | None = None
    """Camera names to use, in order (None = all stored cameras)."""
    trajectory_to_keyframe: bool = False
    """Trajectory mode: resample the path to the next keyframe (3DDA CALVIN)."""
    frame_stride: int = 1
    trajectory_target: str = "measured"
    """Trajectory mode: ``measured`` (next measured poses) or ``commanded`` (the store's commanded
    poses; Meta-World stores collected with ``--action-target commanded``). ``SamplerConfig``."""
    val_fraction: float = 0.1
    """Episodes held out per task for validation (at least one stays for training)."""
    split_seed: int = 0
    augment_rescale: bool = False
    """3DDA's joint RGB/XYZ random rescale (training only)."""
    rescale_range: tuple[float, float] = (0.75, 1.25)
    augment_translate: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Training only: move each sample's scene, gripper history and target by one offset, uniform
    in ± these half-widths per axis (x, y, z metres; 0 = off). The crop is the observation's, so
    the frozen-feature and region caches stay valid (``data/augment.py``, ``translate_poses``)."""
    skip_corrupt: bool = False
    """Skip (and report) corrupt episodes instead of failing."""
    num_workers: int = 0
    """DataLoader worker processes (0: load in the training process)."""

    def __post_init__(self) -> None:
        if self.mode not in ("keypose", "trajectory"):
            raise InvalidInputError(f"data.mode must be 'keypose' or 'trajectory', got {self.mode!r}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise InvalidInputError(f"data.val_fraction must be in [0, 1), got {self.val_fraction}")
        self.rescale_range = tuple(float(v) for v in self.rescale_range)
        if len(self.rescale_range) != 2 or not 0 < self.rescale_range[0] <= self.rescale_range[1]:
            raise InvalidInputError("data.rescale_range must be (low, high) with 0 < low <= high, got "
                                    f"{self.rescale_range}")
        if self.num_workers < 0:
            raise InvalidInputError("data.num_workers must be >= 0")
        self.augment_translate = tuple(float(v) for v in self.augment_translate)
        if len(self.augment_translate) != 3 or not all(0.0 <= v < float("inf") for v in self.augment_translate):
            raise InvalidInputError("data.augment_translate must be three finite half-widths >= 0 (x, y, z metres), "
                                    f"got {list(self.augment_translate)}")


@dataclass
class OptimConfig:
    """Optimiser and schedule (paper: Adam, lr 1e-4, batch 160)."""

    optimizer: str = "adam"
    """``adam`` or ``adamw``."""
    lr: float = 1e-4
    weight_decay: float = 0.0
    betas: tuple[float, float] = (0.9, 0.999)
    batch_size: int = 160
    """Per-process batch; global batch = batch_size × processes × grad_accumulation."""
    grad_accumulation: int = 1
    grad_clip: float = 0.0
    """Max gradient norm (0 = no clipping)."""
    schedule: str = "constant"
    """``constant`` (the paper) or ``cosine`` (from ``lr`` after the warm-up down towards
    ``lr × min_lr_ratio`` at ``max_steps``)."""
    warmup_steps: int = 0
    """Linear warm-up from ``lr / warmup_steps`` to ``lr`` over these first steps (either schedule)."""
    min_lr_ratio: float = 0.0
    """Cosine schedule: the final learning rate as a fraction of ``lr``, in [0, 1]."""
    # --- EMA of the weights (validated and deployed when on) --------------------------
    ema: bool = False
    ema_decay: float = 0.999
    """Decay of the exponential moving average (its largest value when ``ema_warmup``)."""
    ema_warmup: bool = True
    """Decay of the n-th update = ``min(ema_decay, (1 + n) / (10 + n))``, so the average is not
    dominated by the random initialisation early on; false = ``ema_decay`` from the first update."""

    def __post_init__(self) -> None:
        if self.optimizer not in ("adam", "adamw"):
            raise InvalidInputError(f"optim.optimizer must be 'adam' or 'adamw', got {self.optimizer!r}")
        if not self.lr > 0:
            raise InvalidInputError(f"optim.lr must be > 0, got {self.lr}")
        if self.batch_size < 1 or self.grad_accumulation < 1:
            raise InvalidInputError("optim.batch_size and optim.grad_accumulation must be >= 1")
        if self.schedule not in ("constant", "cosine"):
            raise InvalidInputError(f"optim.schedule must be 'constant' or 'cosine', got {self.schedule!r}")
        if self.warmup_steps < 0 or self.grad_clip < 0 or self.weight_decay < 0:
            raise InvalidInputError("optim.warmup_steps, grad_clip and weight_decay must be >= 0")
        if not 0.0 < self.ema_decay < 1.0:
            raise InvalidInputError(f"optim.ema_decay must be in (0, 1), got {self.ema_decay}")
        if not 0.0 <= self.min_lr_ratio <= 1.0:
            raise InvalidInputError(f"optim.min_lr_ratio must be in [0, 1], got {self.min_lr_ratio}")
        if not isinstance(self.ema_warmup, bool):
            raise InvalidInputError(f"optim.ema_warmup must be true or false, got {self.ema_warmup!r}")
        self.betas = tuple(float(b) for b in self.betas)


SCHEDULE_HORIZONS = ("max_steps", "budget")


@dataclass
class TrainConfig:
    """One training run."""

    model: PolicyConfig = field(default_factory=PolicyConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    # --- run control ----------------------------------------------------------------
    max_steps: int = 600_000
    """Optimiser steps (3DDA trained RLBench for 600k iterations)."""
    time_budget_minutes: float = 0.0
    """Stop (and checkpoint) after this much training time; 0 = no limit."""
    schedule_horizon: str = "max_steps"
    """Where the cosine learning-rate schedule ends: ``max_steps``, or ``budget`` (needs
    ``time_budget_minutes``): once warm-up is over the trainer times its steps so far and ends the
    schedule, and the run, at the steps that fit the budget left (at most ``max_steps``), so a
    budgeted run finishes with its learning rate decayed instead of being cut off mid-schedule."""
    schedule_peers: str = ""
    """With ``schedule_horizon="budget"``: a folder shared by runs that should train the same
    steps (variants compared under one budget); each publishes its plan there and ends at the
    smallest plan of them all, the slowest run's, or at the step a finished run ended at
    (``patchalign.train.schedule_peers``). Empty: off."""
    seed: int = 0
    precision: str = "fp32"
    """``fp32``, ``bf16`` (autocast on CPU and CUDA) or ``auto``: bf16 where the device multiplies
    it natively (CUDA with bf16, CPUs with AMX-BF16 / AVX512-BF16), fp32 elsewhere, where bf16
    would be tens of times slower (``patchalign.precision``)."""
    compile: bool = False
    """``torch.compile`` the action expert."""
    device: str = "auto"
    num_threads: int = 0
    """torch intra-op threads per process (0 = torch's default, one per core). On a CPU shared
    with other jobs, 1 can be several times faster than oversubscribing the cores."""
    feature_cache: str = "off"
    """``off``, ``auto`` (cache frozen CLIP features next to the store when augmentation is off),
    or a folder for the cache."""
    feature_cache_dtype: str = "float32"
    """Storage dtype of cached features: ``float32`` (exact) or ``float16`` (half the disk)."""
    region_cache: str = "off"
    """``off`` (a fresh point subset per sample and step), ``auto`` (the subset of a training
    sample is one of ``region_cache_draws`` fixed draws per frame, whose subset, FPS centres and
    kNN groups are computed once, next to the store), or a folder for that cache. Needs
    augmentation off; variants without the region branch ignore it."""
    region_cache_draws: int = 4
    """Subset draws per frame with ``region_cache`` on (one is picked per sample and step)."""
    # --- logging, validation, checkpoints ----------------------------------------------
    log_every: int = 10
    val_every: int = 1000
    val_batches: int = 4
    """Validation batches per evaluation (0 = the whole validation split)."""
    val_sample_actions: bool = True
    """Also sample actions on validation batches (position/rotation/openness errors)."""
    checkpoint_every: int = 5000
    keep_last: int = 3
    best_metric: str = "val/position_error_cm"
    """Validation metric that picks ``checkpoints/best`` (lower is better)."""
    wandb: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        if isinstance(self.model, dict):
            self.model = PolicyConfig.from_dict(self.model)
        if isinstance(self.data, dict):
            self.data = DataConfig(**self.data)
        if isinstance(self.optim, dict):
            self.optim = OptimConfig(**self.optim)
        if self.max_steps < 1:
            raise InvalidInputError(f"max_steps must be >= 1, got {self.max_steps}")
        validate_precision(self.precision)
        for name in ("log_every", "val_every", "checkpoint_every", "keep_last"):
            if getattr(self, name) < 1:
                raise InvalidInputError(f"{name} must be >= 1")
        if self.feature_cache_dtype not in ("float32", "float16"):
            raise InvalidInputError("feature_cache_dtype must be 'float32' or 'float16', got "
                                    f"{self.feature_cache_dtype!r}")
        if self.num_threads < 0:
            raise InvalidInputError(f"num_threads must be >= 0 (0 = torch's default), got {self.num_threads}")
        if self.schedule_horizon not in SCHEDULE_HORIZONS:
            raise InvalidInputError(f"schedule_horizon must be one of {SCHEDULE_HORIZONS}, got "
                                    f"{self.schedule_horizon!r}")
        if self.schedule_horizon == "budget" and self.time_budget_minutes <= 0:
            raise InvalidInputError("schedule_horizon='budget' needs time_budget_minutes > 0 (the budget it plans for)")
        if self.schedule_peers and self.schedule_horizon != "budget":
            raise InvalidInputError("schedule_peers shares budget plans: it needs schedule_horizon='budget'")
        if self.time_budget_minutes < 0 or self.val_batches < 0:
            raise InvalidInputError("time_budget_minutes and val_batches must be >= 0")
        if self.data.mode == "keypose" and self.model.horizon != 1:
            raise InvalidInputError("keypose mode predicts one pose: model.horizon must be 1, got "
                                    f"{self.model.horizon}")
        if self.best_metric not in LOSS_METRICS + ACTION_METRICS:
            raise InvalidInputError(
                f"best_metric {self.best_metric!r} is not a lower-is-better validation metric; "
                f"choose one of {', '.join(LOSS_METRICS + ACTION_METRICS)}"
            )
        if self.best_metric in ACTION_METRICS and not self.val_sample_actions:
            raise InvalidInputError(f"best_metric {self.best_metric!r} needs val_sample_actions=true "
                                    f"(or pick a loss metric: {', '.join(LOSS_METRICS)})")
        if self.feature_cache != "off" and self.data.augment_rescale:
            raise InvalidInputError(
                "feature_cache needs data.augment_rescale=false: cached CLIP features are of the "
                "un-augmented images"
            )
        if self.region_cache != "off" and self.data.augment_rescale:
            raise InvalidInputError("region_cache needs data.augment_rescale=false: cached regions are of the "
                                    "un-augmented point clouds")
        if self.region_cache_draws < 1:
            raise InvalidInputError(f"region_cache_draws must be >= 1, got {self.region_cache_draws}")

    # --- serialisation -----------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["model"] = self.model.to_dict()
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "TrainConfig":
        data = dict(data)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise InvalidInputError(f"unknown TrainConfig field(s): {unknown}")
        sections = {"model": PolicyConfig, "data": DataConfig, "optim": OptimConfig}
        for name, section_cls in sections.items():
            if name in data and not isinstance(data[name], (dict, section_cls)):
                raise InvalidInputError(f"TrainConfig.{name} must be a JSON object of {section_cls.__name__} "
                                        f"fields, got {data[name]!r}")
            if name in data and isinstance(data[name], dict):
                fields = {f.name for f in dataclasses.fields(section_cls)}
                if name == "model":
                    fields |= set(RENAMED_FIELDS)  # PolicyConfig.from_dict maps them
                bad = sorted(set(data[name]) - fields)
                if bad:
                    raise InvalidInputError(f"unknown {name} field(s): {bad}")
                data[name] = section_cls(**data[name]) if name != "model" else PolicyConfig.from_dict(data[name])
        return cls(**data)

    def save(self, path: str | Path) -> None:
        """Write the configuration as JSON (temp file + rename: never half-written)."""
        write_json_atomic(path, self.to_dict(), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "TrainConfig":
        """A configuration from JSON text (a saved config or a preset; a preset's ``_comment`` is
        dropped)."""
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise InvalidInputError(f"a TrainConfig must be JSON: {err}") from err
        return cls._from_document(data)

    @classmethod
    def _from_document(cls, data: Any) -> "TrainConfig":
        if not isinstance(data, dict):
            raise InvalidInputError(f"a TrainConfig is a JSON object, got {type(data).__name__}")
        data = dict(data)
        data.pop(COMMENT_KEY, None)
        return cls.from_dict(data)

    @classmethod
    def load(cls, path: str | Path) -> "TrainConfig":
        """The configuration in a JSON file (:meth:`save`'s, or a preset-like file).

        Raises:
            InputNotFoundError: no such file; InvalidInputError: not JSON, or not a valid config
            (the message names the file).
        """
        data = read_json_input(path, "the config file")
        try:
            return cls._from_document(data)
        except InvalidInputError as err:
            raise InvalidInputError(f"the config file {path}: {err}") from err


# --- presets --------------------------------------------------------------------------------
def preset_names() -> list[str]:
    folder = resources.files("patchalign") / "configs"
    return sorted(p.name[: -len(".json")] for p in folder.iterdir() if p.name.endswith(".json"))


def load_preset(name: str) -> TrainConfig:
    """The preset ``name`` (``patchalign/configs/<name>.json``) as a validated TrainConfig."""
    names = preset_names()
    if name not in names:
        raise InvalidInputError(f"unknown preset {name!r}; available: {', '.join(names)}")
    return TrainConfig.from_json((resources.files("patchalign") / "configs" / f"{name}.json").read_text())


def _matches(value: Any, hint: Any) -> bool:
    """Whether a JSON-parsed ``value`` fits the annotation ``hint`` (outer type only)."""
    if hint is Any:
        return True
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return any(_matches(value, h) for h in typing.get_args(hint))
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is str:
        return isinstance(value, str)
    if origin in (list, tuple) or hint in (list, tuple):
        return isinstance(value, (list, tuple))
    if origin is dict or hint is dict:
        return isinstance(value, dict)
    return True


def _parse_value(key: str, raw: str, current: Any, hint: Any) -> Any:
    """``raw`` (JSON, or a bare string) as a value of the field's type, or a ValueError."""
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw  # a bare string
    if hint is bool and isinstance(value, str) and value.lower() in ("true", "false", "yes", "no"):
        value = value.lower() in ("true", "yes")
    if not _matches(value, hint):
        shown = getattr(hint, "__name__", None) or str(hint).replace("typing.", "")
        example = ' (a JSON list, e.g. \'["front"]\')' if "list" in str(hint) or "tuple" in str(hint) else ""
        raise InvalidInputError(f"override {key}={raw!r}: expected {shown}{example}, got {type(value).__name__}")
    if isinstance(current, float) and isinstance(value, int):
        value = float(value)
    elif isinstance(current, tuple) and isinstance(value, list):
        value = tuple(value)
    return value


def apply_overrides(config: TrainConfig, overrides: list[str]) -> TrainConfig:
    """Apply ``section.field=value`` (or ``field=value`` for top-level fields) overrides."""
    data = config.to_dict()
    for item in overrides:
        if "=" not in item:
            raise InvalidInputError(f"override {item!r} must look like section.field=value")
        key, raw = item.split("=", 1)
        parts = key.strip().split(".")
        target, cls = data, TrainConfig
        for part in parts[:-1]:
            if part not in ("model", "data", "optim") or not isinstance(target.get(part), dict):
                raise InvalidInputError(f"unknown config section {part!r} in {key!r} (sections: model, data, optim)")
            target = target[part]
            cls = {"model": PolicyConfig, "data": DataConfig, "optim": OptimConfig}[part]
        name = parts[-1]
        hints = typing.get_type_hints(cls)
        if name not in hints or name not in target:
            fields = sorted(f.name for f in dataclasses.fields(cls))
            raise InvalidInputError(f"unknown field {key!r}; {cls.__name__} has: {', '.join(fields)}")
        target[name] = _parse_value(key, raw.strip(), target[name], hints[name])
    return TrainConfig.from_dict(data)


def describe_fields() -> str:
    """A listing of every overridable field with its default (for ``--help``)."""
    lines = []
    for section, cls in (("", TrainConfig), ("model.", PolicyConfig), ("data.", DataConfig), ("optim.", OptimConfig)):
        for f in dataclasses.fields(cls):
            if f.name in ("model", "data", "optim", "extra"):
                continue
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            lines.append(f"  {section}{f.name} = {json.dumps(default) if not isinstance(default, tuple) else list(default)}")
    return "\n".join(lines)
