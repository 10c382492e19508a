"""What the converters of external benchmark data share.

Each benchmark's own format becomes :class:`~patchalign.data.Episode` objects in an
:class:`~patchalign.data.EpisodeStore` (``docs/contracts.md``); nothing downstream knows which
benchmark a sample came from. The converters: :mod:`patchalign.envs.rlbench.format`
(3D Diffuser Actor's packaged ``.dat`` demos and raw RLBench demos -> keyframe episodes) and
:mod:`patchalign.envs.calvin.format` (CALVIN's per-frame ``.npz`` + language segments ->
one dense episode per segment); the keyframe rule is :mod:`patchalign.envs.keyframes`;
the command is ``patchalign convert`` (:mod:`patchalign.apps.convert`).

The benchmarks ship pickles (RLBench's ``Demo`` objects, 3DDA's tensors, CALVIN's annotation
``.npy``), and unpickling runs whatever a file names. :func:`restricted_loads` only resolves an
allow-list of harmless globals (containers, numpy arrays, torch tensors) plus the stand-in
classes a reader asks for, so a tampered data file fails with an error naming the global it
wanted instead of running code.
"""

from __future__ import annotations

import io
import os
import pickle
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from patchalign.errors import InputExistsError, InvalidInputError, UserInputError

if TYPE_CHECKING:
    from patchalign.data import EpisodeStore

__all__ = ["ConversionSummary", "UnsafePickleError", "open_output_store", "restricted_loads", "save_npy_atomic"]


# ------------------------------------------------------------ safe unpickling
class UnsafePickleError(UserInputError, pickle.UnpicklingError):
    """A pickle asked for a global outside the readers' allow-list."""


# Globals that only build plain data. Everything else is refused.
_SAFE_GLOBALS: frozenset[tuple[str, str]] = frozenset(
    {
        ("builtins", name)
        for name in ("range", "slice", "set", "frozenset", "complex", "bytearray", "list", "dict", "tuple",
                     "int", "float", "str", "bool", "bytes", "object")
    }
    | {
        ("copyreg", "_reconstructor"),  # protocol 0/1 instances of allowed classes
        ("_codecs", "encode"),  # protocol 2 bytes
        ("collections", "OrderedDict"),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
    }
    | {
        (module, name)
        for module in ("numpy.core.multiarray", "numpy._core.multiarray")
        for name in ("_reconstruct", "scalar")
    }
    | {(module, "_frombuffer") for module in ("numpy.core.numeric", "numpy._core.numeric")}
    | {("torch._utils", name) for name in ("_rebuild_tensor", "_rebuild_tensor_v2", "_rebuild_parameter")}
)


def _load_torch_storage(data: bytes) -> Any:
    """Stand-in for ``torch.storage._load_from_bytes``.

    torch's own version calls ``torch.load(..., weights_only=False)``, which
    would unpickle the nested payload without any restriction; torch's
    weights-only loader accepts exactly storages and tensors.
    """
    import torch

    return torch.load(io.BytesIO(data), weights_only=True, map_location="cpu")


_REPLACED_GLOBALS: dict[tuple[str, str], Callable[..., Any]] = {
    ("torch.storage", "_load_from_bytes"): _load_torch_storage,
}

Resolver = Callable[[str, str], "type | None"]


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file: io.BytesIO, *, resolver: Resolver | None, source: str) -> None:
        super().__init__(file)
        self._resolver = resolver
        self._source = source

    def find_class(self, module: str, name: str) -> Any:
        if self._resolver is not None:
            standin = self._resolver(module, name)
            if standin is not None:
                return standin
        if (module, name) in _REPLACED_GLOBALS:
            return _REPLACED_GLOBALS[(module, name)]
        if (module, name) in _SAFE_GLOBALS:
            return super().find_class(module, name)
        raise UnsafePickleError(
            f"{self._source}: the pickle refers to {module}.{name}, which is not on the readers' allow-list "
            "(plain containers, numpy arrays, torch tensors); refusing to load it"
        )


def restricted_loads(data: bytes, *, source: str, resolver: Resolver | None = None) -> Any:
    """Unpickle ``data`` resolving only allow-listed globals.

    Args:
        data: the pickle bytes.
        source: what the bytes are (a file path), for error messages.
        resolver: ``(module, name) -> class or None``; lets a reader map the
            classes of a package that is not installed (e.g. ``rlbench.demo.Demo``)
            to light stand-ins.

    Raises:
        UnsafePickleError: the pickle names a global outside the allow-list.
        ValueError: the bytes are not a readable pickle (truncated, corrupt).
    """
    try:
        return _RestrictedUnpickler(io.BytesIO(data), resolver=resolver, source=source).load()
    except UnsafePickleError:
        raise
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError) as err:
        raise InvalidInputError(f"{source}: not a readable pickle ({type(err).__name__}: {err}); is the file "
                                "truncated?") from err


# ------------------------------------------------------- converter plumbing
@dataclass
class ConversionSummary:
    """What a converter wrote.

    Attributes:
        store_path: the episode store written to.
        episodes: number of episodes written.
        per_task: episodes written per task name.
        warnings: human-readable warnings (also logged), e.g. missing text.
    """

    store_path: Path
    episodes: int = 0
    per_task: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def count(self, task: str) -> None:
        """Record one written episode of ``task``."""
        self.episodes += 1
        self.per_task[task] = self.per_task.get(task, 0) + 1


def open_output_store(out_store: "str | os.PathLike | EpisodeStore", *, append: bool, metadata: dict[str, Any]) -> "EpisodeStore":
    """The store a converter writes to.

    Args:
        out_store: an open store, or the folder of a store to create.
        append: with a folder, reuse an existing store instead of failing.
        metadata: merged into the store's ``store.json`` metadata.
    """
    from patchalign.data import EpisodeStore
    from patchalign.data.store import STORE_FILE

    if isinstance(out_store, EpisodeStore):
        if metadata:
            out_store.update_metadata(**metadata)
        return out_store
    if not append and (Path(out_store) / STORE_FILE).exists():
        raise InputExistsError(f"{out_store} already holds an episode store; add to it with append=True "
                               "(--append) or choose another output folder")
    return EpisodeStore.create(out_store, exist_ok=append, metadata=metadata)


def save_npy_atomic(path: Path, array: np.ndarray) -> None:
    """Write ``array`` to ``path`` (``.npy``) via a temp file and a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    temp = path.with_name(f".tmp-{path.stem}-{uuid.uuid4().hex[:8]}.npy")
    try:
        with open(temp, "wb") as handle:
            np.save(handle, array, allow_pickle=False)
        os.replace(temp, path)
    except BaseException:
        temp.unlink(missing_ok=True)
        raise
