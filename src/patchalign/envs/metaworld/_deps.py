"""Importing the optional Meta-World extra, with the rendering backend set first.

``metaworld`` imports ``mujoco``, and MuJoCo reads ``MUJOCO_GL`` only once,
at import; every module of this package therefore imports metaworld through
:func:`import_metaworld`, which picks a headless backend first when needed.
"""

from __future__ import annotations

from types import ModuleType

from patchalign.envs.rendering import ensure_gl_backend
from patchalign.errors import MissingExtraError

INSTALL_HINT = "pip install 'patchalign[metaworld]'"

# At import, so that a `import mujoco` written after `import patchalign.envs.metaworld.env`
# (the natural order in a script) still gets a headless backend.
ensure_gl_backend()


def import_metaworld() -> ModuleType:
    """Import and return ``metaworld`` (which imports ``mujoco``).

    Raises:
        MissingExtraError: (an ImportError) saying how to install the extra
            when metaworld or mujoco is missing.
    """
    ensure_gl_backend()
    try:
        import metaworld
        import metaworld.env_dict  # noqa: F401 - the task registry used by the env
    except ImportError as err:
        raise MissingExtraError(
            f"the Meta-World benchmark needs the 'metaworld' extra (metaworld and mujoco), which is not installed "
            f"({err}): {INSTALL_HINT}"
        ) from err
    return metaworld
