"""Checkpoints: one folder per step, written atomically, with ``last`` and ``best`` pointers.

Layout of a run folder::

    OUT/checkpoints/00001000/   config.json (policy config + full train config),
                                model.safetensors (trainable weights; the EMA ones in EMA runs),
                                training_state.pt (optimizer, scheduler, EMA, raw weights of EMA
                                runs, step, RNG, sampler position, validation history)
    OUT/checkpoints/last -> 00001000    (symlink, replaced atomically)
    OUT/checkpoints/best -> 00000500    (lowest validation metric so far)

A checkpoint folder is assembled under ``checkpoints/.tmp-*``, flushed to disk and renamed into
place, so a run killed mid-write leaves at most a temp folder that is never picked up (and is
removed by the next save); ``resolve_checkpoint`` falls back to the newest complete step folder
when ``last`` is missing. A checkpoint folder is also a valid
``PatchAlignPolicy.from_pretrained`` folder.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import uuid
from pathlib import Path
from typing import Any

from patchalign.configuration import CONFIG_NAME, WEIGHTS_NAME
from patchalign.errors import InputNotFoundError, InvalidInputError, read_json_input

log = logging.getLogger(__name__)

STATE_NAME = "training_state.pt"
RUN_CONFIG_NAME = "train_config.json"
STEP_DIGITS = 8


def checkpoints_dir(run_dir: Path) -> Path:
    return Path(run_dir) / "checkpoints"


def step_dirs(run_dir: Path) -> list[Path]:
    """Complete step checkpoints of a run, oldest first."""
    root = checkpoints_dir(run_dir)
    if not root.is_dir():
        return []
    found = [p for p in root.iterdir() if p.is_dir() and not p.is_symlink() and p.name.isdigit()
             and (p / STATE_NAME).is_file()]
    return sorted(found, key=lambda p: int(p.name))


def _point(root: Path, name: str, target: Path) -> None:
    """Atomically make ``root/name`` a relative symlink to ``target``."""
    tmp = root / f".{name}-{uuid.uuid4().hex[:8]}"
    os.symlink(target.name, tmp)
    os.replace(tmp, root / name)


def write_checkpoint(
    run_dir: Path,
    step: int,
    *,
    save_model,
    train_config: dict[str, Any],
    state: dict[str, Any],
    mark_best: bool = False,
    keep_last: int = 3,
) -> Path:
    """Write the checkpoint of ``step`` and update the pointers.

    Args:
        save_model: ``callable(folder)`` writing CONFIG_NAME + WEIGHTS_NAME into folder.
        train_config: the full resolved training configuration (stored in config.json).
        state: the training state (torch-serialisable).
        mark_best: point ``best`` at this checkpoint.
        keep_last: step checkpoints kept besides the ones ``last``/``best`` point at.
    """
    root = checkpoints_dir(run_dir)
    root.mkdir(parents=True, exist_ok=True)
    for stale in root.glob(".tmp-*"):
        shutil.rmtree(stale, ignore_errors=True)
    final = root / f"{step:0{STEP_DIGITS}d}"
    tmp = root / f".tmp-{step}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        save_model(tmp)
        meta = json.loads((tmp / CONFIG_NAME).read_text())
        meta["train_config"] = train_config
        meta["step"] = step
        (tmp / CONFIG_NAME).write_text(json.dumps(meta, indent=2, sort_keys=True))
        import torch

        torch.save(state, tmp / STATE_NAME)
        _fsync_tree(tmp)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if final.exists():
        # Same step written before (a resumed run retracing steps, or a folder left without its
        # state file): move the old one aside first so a complete checkpoint of this step exists
        # at every moment but the two renames.
        old = root / f".tmp-old-{step}-{uuid.uuid4().hex[:8]}"
        os.rename(final, old)
        os.rename(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(tmp, final)
    _point(root, "last", final)
    if mark_best:
        _point(root, "best", final)
    prune(run_dir, keep_last)
    return final


def _fsync_tree(folder: Path) -> None:
    """Flush a folder's files to disk before it is renamed into place (a power cut must not
    leave a 'complete' checkpoint with empty files)."""
    for path in folder.iterdir():
        if path.is_file():
            with open(path, "rb") as handle:
                os.fsync(handle.fileno())


def prune(run_dir: Path, keep_last: int) -> None:
    """Delete old step checkpoints, never the ones ``last`` or ``best`` point at."""
    root = checkpoints_dir(run_dir)
    protected = {(root / name).resolve() for name in ("last", "best") if (root / name).exists()}
    steps = step_dirs(run_dir)
    for folder in steps[: max(0, len(steps) - keep_last)]:
        if folder.resolve() not in protected:
            shutil.rmtree(folder, ignore_errors=True)


def resolve_checkpoint(path: str | os.PathLike) -> Path:
    """A run folder (-> its ``checkpoints/last``) or a checkpoint folder -> the checkpoint folder."""
    path = Path(path)
    if path.name.startswith(".tmp-"):
        raise InvalidInputError(f"{path} is a checkpoint still being written (or abandoned mid-write), not a "
                                "checkpoint")
    if (path / STATE_NAME).is_file():
        return path.resolve()
    last = checkpoints_dir(path) / "last"
    if (last / STATE_NAME).is_file():
        return last.resolve()
    steps = step_dirs(path)
    if steps:  # 'last' missing (killed between rename and pointer update): newest complete one
        return steps[-1]
    raise InputNotFoundError(
        f"{path} is neither a checkpoint folder (with {STATE_NAME}) nor a run folder with "
        f"checkpoints/last{'' if path.exists() else ': it does not exist'}"
    )


def is_policy_folder(path: str | os.PathLike) -> bool:
    """Whether ``path`` holds a saved policy (``save_pretrained`` or a step checkpoint)."""
    path = Path(path)
    return (path / CONFIG_NAME).is_file() and (path / WEIGHTS_NAME).is_file()


def policy_folder(path: str | os.PathLike, *, best: bool = False) -> Path:
    """The folder with the weights to load, from any of the three things users pass around.

    Args:
        path: a ``save_pretrained`` folder, a step checkpoint folder, or a run folder (its
            ``checkpoints/last``, or the newest complete step when ``last`` is missing).
        best: for a run folder, its ``checkpoints/best`` (falls back to ``last`` with a warning).

    Raises:
        FileNotFoundError: ``path`` does not exist or holds none of these.
    """
    path = Path(path)
    if not path.exists():
        raise InputNotFoundError(f"checkpoint {path} does not exist")
    if best:
        candidate = checkpoints_dir(path) / "best"
        if is_policy_folder(candidate):
            return candidate.resolve()
        log.warning("%s has no checkpoints/best; using the last checkpoint", path)
    if is_policy_folder(path) and not path.name.startswith(".tmp-"):
        return path.resolve()
    return resolve_checkpoint(path)


def read_checkpoint_config(folder: str | os.PathLike) -> dict[str, Any]:
    """The metadata of a policy folder (its ``config.json``): ``config`` (the policy's), and
    for a training checkpoint ``train_config`` and ``step``."""
    path = Path(folder) / CONFIG_NAME
    if not path.is_file():
        raise InputNotFoundError(f"{folder} has no {CONFIG_NAME}: not a saved policy or checkpoint")
    return _json_object(path, "the policy configuration")


def train_config_of(folder: str | os.PathLike) -> dict[str, Any]:
    """The training configuration (as a dict) of a policy folder; a ``save_pretrained`` folder
    has only the policy's: ``{"model": config, "data": {}}``."""
    meta = read_checkpoint_config(folder)
    return meta.get("train_config") or {"model": meta["config"], "data": {}}


def run_train_config(run_dir: str | os.PathLike) -> dict[str, Any]:
    """The ``train_config.json`` a run folder starts with."""
    path = Path(run_dir) / RUN_CONFIG_NAME
    if not path.is_file():
        raise InputNotFoundError(f"{run_dir} has no {RUN_CONFIG_NAME}: not a training run folder")
    return _json_object(path, "the run configuration")


def _json_object(path: Path, what: str) -> dict[str, Any]:
    data = read_json_input(path, what)
    if not isinstance(data, dict):
        raise InvalidInputError(f"{what} {path} is not a JSON object")
    return data


def load_training_state(folder: Path, map_location: Any = "cpu") -> dict[str, Any]:
    import torch

    # The state holds optimizer tensors, numpy RNG state and python ints: our own file.
    return torch.load(Path(folder) / STATE_NAME, map_location=map_location, weights_only=False)
