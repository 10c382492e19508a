"""The errors of bad input: a mistake the user can fix, told apart from a bug.

The library raises these where it checks what it was given: a configuration field, a preset
or task name, a ``--set`` override, a store, checkpoint or data-set folder, a file that is not
what it should be, an optional extra that is not installed. The command line
(:mod:`patchalign.cli`) prints such an error as one line, ``patchalign <command>: error:
<message>``, and exits with status 2; every other exception is a bug and keeps its traceback
(``patchalign --debug`` or ``PATCHALIGN_DEBUG=1`` shows the traceback of any error).

Each type also derives from the builtin exception a caller would catch for it
(``ValueError``, ``FileNotFoundError``, ``ImportError``), so ``except ValueError`` in user code
and in tests keeps working. The message is the whole story: it names the input, what is wrong
with it and, where there is one, the fix, on one line.
"""

from __future__ import annotations

import os
from pathlib import Path


class UserInputError(Exception):
    """A mistake in what the user gave (never raised itself: raise one of the subclasses)."""


class InvalidInputError(UserInputError, ValueError):
    """A bad value or name (a config field, a task, an override), or a file with the wrong contents."""


class IndexOutOfRangeError(UserInputError, IndexError):
    """An index the user gave (an episode, a frame) is outside what the data holds."""


class InputNotFoundError(UserInputError, FileNotFoundError):
    """A file or folder the user named is not there (a store, a checkpoint, a data-set split)."""


class InputExistsError(UserInputError, FileExistsError):
    """An output path the user named already holds something that must not be overwritten."""


class MissingExtraError(UserInputError, ImportError):
    """An optional dependency is not installed; the message says what to install."""


class UnavailableError(UserInputError, RuntimeError):
    """Something the command needs is not available as this machine is set up: pretrained weights
    that cannot be fetched, an unsupported version of a dependency, an output folder another run holds."""


def missing_extra(what: str, extra: str, err: ImportError) -> MissingExtraError:
    """The error for ``what`` needing the optional extra ``extra`` (``pip install 'patchalign[extra]'``).

    Args:
        what: the feature that needs it, e.g. ``"the Meta-World benchmark"``.
        extra: the extra's name in pyproject.toml, e.g. ``"metaworld"``.
        err: the failed import (its message names the missing module).
    """
    return MissingExtraError(f"{what} needs the '{extra}' extra, which is not installed ({err}): "
                             f"pip install 'patchalign[{extra}]'")


def existing_path(path: str | os.PathLike, what: str, *, kind: str = "any") -> Path:
    """``path`` as a :class:`~pathlib.Path`, or an :class:`InputNotFoundError` naming ``what``.

    Args:
        path: the path the user gave.
        what: what it should be, for the message, e.g. ``"--ceiling report"``.
        kind: ``"file"``, ``"dir"`` or ``"any"``.
    """
    path = Path(path)
    ok = {"file": path.is_file, "dir": path.is_dir, "any": path.exists}[kind]()
    if not ok:
        if path.exists():
            raise InvalidInputError(f"{what} {path} is not a {'file' if kind == 'file' else 'folder'}")
        raise InputNotFoundError(f"{what} {path} does not exist")
    return path


def read_json_input(path: str | os.PathLike, what: str) -> object:
    """The parsed contents of a JSON file the user named, or an error naming ``what`` and the problem.

    Raises:
        InputNotFoundError: the file is not there.
        InvalidInputError: it is not a file, not readable as text, or not JSON.
    """
    import json

    path = existing_path(path, what, kind="file")
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise InvalidInputError(f"{what} {path} is not a JSON file ({err})") from err
