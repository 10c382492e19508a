"""Train one fusion variant of a preset on a store: what ``demo`` and ``ablate`` repeat per
(variant, seed)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def train_variant(preset: str, store: Path, run_dir: Path, fusion: str, seed: int, *, minutes: float = 0.0,
                  max_steps: int | None = None, overrides: Sequence[str] = (), progress: bool = False) -> dict[str, Any]:
    """Train ``preset`` with ``model.fusion = fusion`` and ``seed`` on ``store`` into ``run_dir``.

    Resumes an interrupted run and returns a finished one's summary without training
    (:func:`~patchalign.train.trainer.fit_once`).

    Args:
        minutes: wall-clock training budget (0: none).
        max_steps: step limit (``None``: the preset's).
        overrides: further ``field=value`` settings, applied last.
    """
    from patchalign.train.config import apply_overrides, load_preset
    from patchalign.train.trainer import fit_once

    sets = [f"data.store={json.dumps(str(store))}", f"model.fusion={json.dumps(fusion)}", f"seed={seed}",
            f"progress={json.dumps(progress)}"]
    if minutes:
        sets.append(f"time_budget_minutes={minutes}")
    if max_steps:
        sets.append(f"max_steps={max_steps}")
    return fit_once(apply_overrides(load_preset(preset), [*sets, *overrides]), run_dir)
