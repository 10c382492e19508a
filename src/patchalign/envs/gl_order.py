"""The one import-order rule every simulator obeys: the policy stack first, GL second.

Importing triton (diffusers -> torch._dynamo -> triton) in a process that already holds an
EGL context segfaults inside libc, whichever simulator made the context: MuJoCo's renderer
(Meta-World), PyBullet's EGL plugin (CALVIN) or CoppeliaSim (RLBench). A checkpoint loaded
lazily, on the first prediction, is exactly that order. So every place that creates a GL
context calls :func:`import_policy_stack` first — :class:`patchalign.envs.rendering.RgbdRenderer`,
:func:`patchalign.envs.calvin.evaluate.make_calvin_env` and :func:`patchalign.envs.rlbench.evaluate.make_rlbench_env`
— and no command, worker or script has to remember the rule. ``tests/test_gl_order.py`` checks
each benchmark's factory in a fresh process.
"""

from __future__ import annotations

import importlib.util
import sys

__all__ = ["import_policy_stack", "policy_stack_imported"]


def import_policy_stack() -> None:
    """Import the policy's modules (and through diffusers, torch._dynamo and triton) now.

    Idempotent and cheap once done. Call it before creating any GL context.
    """
    import patchalign.policy.modeling  # noqa: F401 - diffusers -> torch._dynamo -> triton
    import torch._dynamo  # noqa: F401 - explicit: the segfaulting chain must be in

    if importlib.util.find_spec("triton") is not None:
        import triton  # noqa: F401


def policy_stack_imported() -> bool:
    """Whether :func:`import_policy_stack` (or an equivalent import) has run in this process."""
    if "patchalign.policy.modeling" not in sys.modules or "torch._dynamo" not in sys.modules:
        return False
    return importlib.util.find_spec("triton") is None or "triton" in sys.modules
