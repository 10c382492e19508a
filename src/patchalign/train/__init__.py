"""Training: configuration and presets, the trainer, checkpoints, logging, the feature cache."""

from patchalign.train.config import DataConfig, OptimConfig, TrainConfig, apply_overrides, load_preset, preset_names

__all__ = ["DataConfig", "OptimConfig", "TrainConfig", "apply_overrides", "load_preset", "preset_names"]
