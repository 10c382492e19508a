"""PatchAlign: patch-level semantic-geometric alignment for 3D diffusion policies.

The public face is small::

    from patchalign import PolicyConfig, PatchAlignPolicy
    policy = PatchAlignPolicy(PolicyConfig(fusion="patchalign", backbone_weights="random"))

Heavy submodules (encoders, simulators) are imported lazily so that
``import patchalign`` stays cheap and never needs a simulator.
"""

from __future__ import annotations

__version__ = "0.1.0"

_LAZY = {
    "PolicyConfig": "patchalign.configuration",
    "PatchAlignPolicy": "patchalign.policy.modeling",
    "FUSION_VARIANTS": "patchalign.configuration",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        module = importlib.import_module(_LAZY[name])
        return getattr(module, name)
    raise AttributeError(f"module 'patchalign' has no attribute {name!r}")


__all__ = ["PolicyConfig", "PatchAlignPolicy", "FUSION_VARIANTS", "__version__"]
