"""Reading a run's ``metrics.jsonl``: the validation curves of the model and of the trivial
predictors logged beside it (``val/<metric>``, ``val/<predictor>/<metric>``)."""

from __future__ import annotations

import json
from pathlib import Path

# The trivial predictors the trainer logs, with their plot labels and line styles.
TRIVIAL_LINES = (("hold_still", "hold still (trivial)", "--"), ("constant_velocity", "constant velocity (trivial)", ":"))


def validation_curves(run_dir: Path, metric: str = "position_error_cm") -> dict[str, tuple[list[int], list[float]]]:
    """``{"model" | <trivial predictor>: (steps, values)}`` of ``val/<metric>`` and
    ``val/<predictor>/<metric>`` in a run's ``metrics.jsonl`` (absent keys are left out)."""
    keys = {"model": f"val/{metric}", **{name: f"val/{name}/{metric}" for name, _, _ in TRIVIAL_LINES}}
    curves: dict[str, tuple[list[int], list[float]]] = {}
    path = run_dir / "metrics.jsonl"
    if path.is_file():
        for line in path.read_text().splitlines():
            row = json.loads(line)
            for name, key in keys.items():
                if key in row:
                    steps, values = curves.setdefault(name, ([], []))
                    steps.append(row["step"])
                    values.append(row[key])
    return curves
