"""Training logs: tensorboard scalars, optional wandb, a JSON-lines file, and a progress bar.

Everything goes through :class:`MetricLogger` so the trainer has one call per event; on
ranks other than 0 it is disabled and does nothing.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)


class MetricLogger:
    def __init__(self, out_dir: Path, config: Any, *, enabled: bool = True):
        self.enabled = enabled
        self.writer = None
        self.wandb = None
        self.jsonl = None
        if not enabled:
            return
        out_dir.mkdir(parents=True, exist_ok=True)
        self.jsonl = open(out_dir / "metrics.jsonl", "a", encoding="utf-8")
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(log_dir=str(out_dir / "tensorboard"))
        except ImportError:  # tensorboard is a core dependency, but never fail a run on logging
            log.warning("tensorboard is not importable: scalars go to metrics.jsonl only")
        if getattr(config, "wandb", False):
            try:
                import wandb

                self.wandb = wandb.init(project="patchalign", config=config.to_dict(), dir=str(out_dir))
            except ImportError:
                log.warning("wandb requested but not installed: pip install 'patchalign[wandb]'")

    def log(self, scalars: dict[str, float], step: int) -> None:
        if not self.enabled or not scalars:
            return
        for key, value in scalars.items():
            if self.writer is not None:
                self.writer.add_scalar(key, value, step)
        if self.wandb is not None:
            self.wandb.log(scalars, step=step)
        self.jsonl.write(json.dumps({"step": step, **scalars}) + "\n")
        self.jsonl.flush()

    def progress(self, total: int, initial: int):
        if not self.enabled:
            return None
        from tqdm.auto import tqdm

        return tqdm(total=total, initial=initial, desc="train", unit="step", dynamic_ncols=True)

    def close(self) -> None:
        if not self.enabled:
            return
        if self.writer is not None:
            self.writer.close()
        if self.wandb is not None:
            self.wandb.finish()
        if self.jsonl is not None:
            self.jsonl.close()
