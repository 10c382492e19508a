"""Moved to :mod:`patchalign.configuration` (the fusion layer below the policy reads the same
settings); this name stays for code written against it."""

from patchalign.configuration import (  # noqa: F401
    BETA_SCHEDULES,
    CONFIG_NAME,
    FUSION_VARIANTS,
    FUSIONS_WITH_REGIONS,
    GNFACTOR_LOWER,
    GNFACTOR_UPPER,
    LANGUAGE_ENCODERS,
    PATCH_XYZ_MODES,
    PREDICTION_TYPES,
    SAMPLERS,
    TIMESTEP_SPACINGS,
    WEIGHTS_NAME,
    PolicyConfig,
)
