"""RLBench instructions: the four files they come in (JSON, text, 3DDA's pickle, the raw
demos' ``variation_descriptions.pkl``) read into one table, and their lookup per episode."""

from __future__ import annotations

import json
import logging
import os
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from patchalign.envs.conversion import ConversionSummary, restricted_loads, save_npy_atomic
from patchalign.envs.rlbench.format import INSTRUCTION_FEATURES_DIR, to_numpy
from patchalign.errors import InputNotFoundError, InvalidInputError


logger = logging.getLogger(__name__)

# ============================================================== instructions
@dataclass
class InstructionTable:
    """Instructions per (task, variation): texts and/or precomputed features.

    Attributes:
        texts: ``{(task, variation): [instruction, ...]}``.
        features: ``{(task, variation): (n, L, D) float32}``, e.g. 3DDA's CLIP
            token features (n paraphrases, L = 53 tokens, D = 512).
        source: where the table was read from (for logs and episode meta).
    """

    texts: dict[tuple[str, int], list[str]] = field(default_factory=dict)
    features: dict[tuple[str, int], np.ndarray] = field(default_factory=dict)
    source: str = ""

    def add_texts(self, task: str, variation: int, texts: Iterable[str], where: str) -> None:
        """Append instruction strings for (task, variation)."""
        texts = list(texts)
        if not texts or not all(isinstance(t, str) and t.strip() for t in texts):
            raise InvalidInputError(f"{where}: instructions for {task}+{variation} must be non-empty strings, got "
                                    f"{texts!r}")
        self.texts.setdefault((task, int(variation)), []).extend(t.strip() for t in texts)


def load_instructions(path: str | os.PathLike) -> InstructionTable:
    """Read instructions for RLBench task variations.

    Accepted sources:

    * a folder of raw RLBench demos: every ``variation_descriptions.pkl``
      below it (RLBench's ``{task}/variation{V}/`` or PerAct's
      ``{task}/all_variations/episodes/episode{N}/`` with
      ``variation_number.pkl``);
    * ``.json``: ``{task: {variation: [str, ...] | str}}`` or
      ``{"task+variation": [str, ...] | str}``;
    * ``.txt``: one ``task+variation<TAB>instruction`` per line (``#``
      comments and blank lines ignored; repeated keys add paraphrases);
    * ``.pkl``: 3DDA's ``{task: {variation: Tensor(n, 53, 512)}}`` of CLIP
      token features, or the same nesting with lists of strings.

    Raises:
        FileNotFoundError: the path does not exist.
        ValueError: the content has another structure (named in the message).
    """
    path = Path(path)
    if not path.exists():
        raise InputNotFoundError(f"instructions: {path} does not exist")
    table = InstructionTable(source=str(path))
    if path.is_dir():
        _instructions_from_raw_tree(path, table)
    elif path.suffix == ".json":
        _instructions_from_json(path, table)
    elif path.suffix == ".txt":
        _instructions_from_txt(path, table)
    elif path.suffix in (".pkl", ".pickle"):
        _instructions_from_pickle(path, table)
    else:
        raise InvalidInputError(f"instructions: {path} should be a folder of raw RLBench demos, a .json, .txt or .pkl "
                                "file")
    if not table.texts and not table.features:
        raise InvalidInputError(f"instructions: no instructions found in {path}")
    return table


def split_task_variation(key: str, where: str) -> tuple[str, int]:
    task, sep, variation = str(key).rpartition("+")
    if not sep or not task or not variation.isdigit():
        raise InvalidInputError(f"{where}: expected a key 'task+variation' (e.g. 'close_jar+0'), got {key!r}")
    return task, int(variation)


def _as_text_list(value: Any, where: str) -> list[str]:
    if isinstance(value, str):
        return [value]
    if isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value):
        return list(value)
    raise InvalidInputError(f"{where}: expected a string or a list of strings, got {type(value).__name__}")


def _instructions_from_json(path: Path, table: InstructionTable) -> None:
    try:
        content = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise InvalidInputError(f"instructions: {path} is not valid JSON ({err})") from err
    if not isinstance(content, dict):
        raise InvalidInputError(f"instructions: {path} should hold a JSON object")
    for key, value in content.items():
        if isinstance(value, dict):
            for variation, texts in value.items():
                if not str(variation).isdigit():
                    raise InvalidInputError(f"instructions: {path}: variation keys of {key!r} must be integers, got "
                                            f"{variation!r}")
                table.add_texts(key, int(variation), _as_text_list(texts, f"{path}[{key}][{variation}]"), str(path))
        else:
            task, variation = split_task_variation(key, str(path))
            table.add_texts(task, variation, _as_text_list(value, f"{path}[{key}]"), str(path))


def _instructions_from_txt(path: Path, table: InstructionTable) -> None:
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        key, sep, text = line.partition("\t")
        if not sep:
            raise InvalidInputError(f"instructions: {path}:{number}: expected 'task+variation<TAB>instruction', got "
                                    f"{line!r}")
        task, variation = split_task_variation(key.strip(), f"{path}:{number}")
        table.add_texts(task, variation, [text], f"{path}:{number}")


def _instructions_from_pickle(path: Path, table: InstructionTable) -> None:
    content = restricted_loads(path.read_bytes(), source=str(path))
    if not isinstance(content, dict) or not all(isinstance(v, dict) for v in content.values()):
        raise InvalidInputError(f"instructions: {path}: expected {{task: {{variation: features or [str]}}}}, got "
                                f"{type(content).__name__}")
    for task, per_variation in content.items():
        for variation, value in per_variation.items():
            where = f"{path}[{task!r}][{variation!r}]"
            if isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value):
                table.add_texts(str(task), int(variation), value, where)
                continue
            features = to_numpy(value)
            if features.ndim != 3 or not np.issubdtype(features.dtype, np.floating):
                raise InvalidInputError(f"{where}: expected float features of shape (n, L, D), got {features.shape} "
                                        f"{features.dtype}")
            table.features[(str(task), int(variation))] = features.astype(np.float32)


def read_variation_descriptions(path: Path) -> list[str]:
    content = restricted_loads(path.read_bytes(), source=str(path))
    return _as_text_list(content, str(path))


def variation_of_episode(episode_dir: Path) -> int:
    """RLBench: ``variation{V}/episodes/episodeN``; PerAct: ``variation_number.pkl``."""
    number_file = episode_dir / "variation_number.pkl"
    if number_file.is_file():
        value = restricted_loads(number_file.read_bytes(), source=str(number_file))
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
            raise InvalidInputError(f"{number_file}: expected a pickled int, got {type(value).__name__}")
        return int(value)
    match = re.fullmatch(r"variation(\d+)", episode_dir.parent.parent.name)
    if match is None:
        raise InvalidInputError(
            f"{episode_dir}: cannot tell the variation: no variation_number.pkl and the folder is not under "
            "'{task}/variation{V}/episodes/'"
        )
    return int(match.group(1))


def task_of_episode(episode_dir: Path) -> str:
    """The task folder above ``{variation folder}/episodes/episodeN``."""
    if episode_dir.parent.name != "episodes":
        raise InvalidInputError(
            f"{episode_dir}: expected the raw RLBench layout {{task}}/{{variationV | all_variations}}/episodes/episodeN"
        )
    return episode_dir.parent.parent.parent.name


def _instructions_from_raw_tree(root: Path, table: InstructionTable) -> None:
    for desc in sorted(root.rglob("variation_descriptions.pkl")):
        folder = desc.parent
        if folder.name.startswith("episode") and folder.parent.name == "episodes":
            task, variation = task_of_episode(folder), variation_of_episode(folder)
        else:
            match = re.fullmatch(r"variation(\d+)", folder.name)
            if match is None:
                raise InvalidInputError(f"instructions: {desc} is neither in an episode folder nor in a "
                                        f"'variation{{V}}' folder")
            task, variation = folder.parent.name, int(match.group(1))
        key = (task, variation)
        if key in table.texts:
            continue  # PerAct repeats the descriptions in every episode of a variation
        table.add_texts(task, variation, read_variation_descriptions(desc), str(desc))


class InstructionResolver:
    """Instruction text (and feature sidecar) for each converted (task, variation)."""

    def __init__(self, table: InstructionTable | None, store_root: Path, summary: ConversionSummary) -> None:
        self._table = table
        self._store_root = store_root
        self._summary = summary
        self._warned: set[tuple[str, int]] = set()
        self._written: set[tuple[str, int]] = set()

    def resolve(self, task: str, variation: int, own_texts: Sequence[str] = ()) -> tuple[str, dict[str, Any]]:
        """``(instruction, meta entries)`` for one episode."""
        key = (task, variation)
        texts = list(own_texts)
        if not texts and self._table is not None:
            texts = self._table.texts.get(key, [])
        meta: dict[str, Any] = {}
        if self._table is not None and key in self._table.features:
            meta["instruction_features"] = self._write_features(key)
        if texts:
            meta["instruction_source"] = "text"
            meta["instructions"] = texts
            return texts[0], meta
        # No text exists (3DDA ships CLIP features only): a readable name, never a fake sentence.
        instruction = f"{task.replace('_', ' ')}, variation {variation}"
        meta["instruction_source"] = "features" if "instruction_features" in meta else "task_name"
        if key not in self._warned:
            self._warned.add(key)
            message = (
                f"no instruction text for {task}+{variation}; using {instruction!r}"
                + (" (the CLIP token features are stored in the episode meta)" if "instruction_features" in meta else "")
            )
            logger.warning(message)
            self._summary.warnings.append(message)
        return instruction, meta

    def _write_features(self, key: tuple[str, int]) -> str:
        relative = INSTRUCTION_FEATURES_DIR / f"{key[0]}+{key[1]}.npy"
        if key not in self._written:
            save_npy_atomic(self._store_root / relative, self._table.features[key])
            self._written.add(key)
        return relative.as_posix()
