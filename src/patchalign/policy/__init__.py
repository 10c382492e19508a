"""The action side of PatchAlign: rotary 3D attention, the 3DDA action expert, diffusion, the policy.

``PatchAlignPolicy`` is imported lazily so that reading a configuration (``PolicyConfig``)
does not load open_clip and diffusers.
"""

from patchalign.configuration import FUSION_VARIANTS, PolicyConfig


def __getattr__(name: str):
    if name == "PatchAlignPolicy":
        from patchalign.policy.modeling import PatchAlignPolicy

        return PatchAlignPolicy
    raise AttributeError(f"module 'patchalign.policy' has no attribute {name!r}")


__all__ = ["FUSION_VARIANTS", "PatchAlignPolicy", "PolicyConfig"]
