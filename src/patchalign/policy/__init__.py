"""The action side of PatchAlign: rotary 3D attention, the 3DDA action expert, diffusion, the policy."""

from patchalign.policy.configuration import FUSION_VARIANTS, PolicyConfig
from patchalign.policy.modeling import PatchAlignPolicy

__all__ = ["FUSION_VARIANTS", "PatchAlignPolicy", "PolicyConfig"]
