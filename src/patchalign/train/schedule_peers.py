"""Budget plans shared by runs that should train the same number of steps.

Variants trained under one time budget (``patchalign demo``: side by side, one core each) plan
different step counts when one of them is slower per step, and a comparison at unequal steps
says as much about the steps as about the variants. With ``TrainConfig.schedule_peers`` set to
one folder for all of them, each run publishes its own plan there (one small JSON file per run,
written atomically) and ends its schedule at the smallest plan published, its own included: the
slowest variant's. A run publishes its own plan, not the shared one, so the group follows the
slowest run's current plan up as well as down, until a run finishes: it then publishes the step
it ended at, which binds the others (the faster variant ends at the slower one's plan of that
moment, and the slower one, on a machine with a core freed, would otherwise plan past it).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from patchalign.atomic import write_json_atomic
from patchalign.errors import InvalidInputError


def plan_path(folder: Path, run_dir: Path) -> Path:
    """The file in ``folder`` where the run training into ``run_dir`` publishes its plan."""
    key = hashlib.sha1(str(Path(run_dir).resolve()).encode()).hexdigest()[:16]
    return Path(folder) / f"{key}.json"


def publish_plan(folder: Path, run_dir: Path, schedule_end: int) -> None:
    write_json_atomic(plan_path(folder, run_dir), {"run": str(Path(run_dir).resolve()),
                                                   "schedule_end": int(schedule_end)})


def published_plans(folder: Path) -> dict[str, int]:
    """Run folder -> planned schedule end, of every plan in ``folder`` (none if it is missing)."""
    plans: dict[str, int] = {}
    folder = Path(folder)
    if not folder.is_dir():
        return plans
    for path in sorted(folder.glob("*.json")):
        if path.name.startswith("."):  # an atomic write in progress
            continue
        try:
            record = json.loads(path.read_text())
            plans[str(record["run"])] = int(record["schedule_end"])
        except (ValueError, KeyError, TypeError) as err:
            raise InvalidInputError(f"{path} is not a schedule plan (a JSON object with 'run' and 'schedule_end'): "
                                    f"{err}; schedule_peers must be a folder used only for these plans") from None
    return plans


def shared_schedule_end(folder: Path, run_dir: Path, own_end: int, step: int) -> int:
    """Publish ``own_end`` for ``run_dir`` and return the group's end: the smallest plan in
    ``folder``, but at least ``step + 1`` (a run past it ends after its next step)."""
    publish_plan(folder, run_dir, own_end)
    return max(step + 1, min(published_plans(folder).values()))
