"""Workspace bounds: the box the robot works in, and the [-1, 1] normalisation.

Points outside the workspace are dropped before the geometric branch
(method.md §2b), and positions of the trajectory, gripper history and point
cloud are normalised per axis to [-1, 1] by the workspace bounds (method.md
§4). ``GNFACTOR_BOUNDS`` are the bounds 3D Diffuser Actor uses for the
PerAct/GNFactor RLBench tasks (after its 0.08 m buffer; formats.md).

Every method accepts torch tensors or NumPy arrays of shape (..., 3) and
returns the same kind.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Union

import numpy as np
import torch

from patchalign.configuration import GNFACTOR_LOWER, GNFACTOR_UPPER

__all__ = ["WorkspaceBounds", "GNFACTOR_BOUNDS"]

ArrayLike = Union[torch.Tensor, np.ndarray]


def _as_triple(value: Any, name: str) -> tuple[float, float, float]:
    try:
        triple = tuple(float(v) for v in value)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be 3 numbers (x, y, z), got {value!r}") from err
    if len(triple) != 3:
        raise ValueError(f"{name} must be 3 numbers (x, y, z), got {len(triple)}: {value!r}")
    if not all(math.isfinite(v) for v in triple):
        raise ValueError(f"{name} must be finite, got {triple}")
    return triple  # type: ignore[return-value]


def _check_points(xyz: ArrayLike, name: str) -> None:
    if not isinstance(xyz, (torch.Tensor, np.ndarray)):
        raise TypeError(f"{name} must be a torch.Tensor or numpy.ndarray, got {type(xyz).__name__}")
    if xyz.ndim < 1 or xyz.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (..., 3), got {tuple(xyz.shape)}")


@dataclass(frozen=True)
class WorkspaceBounds:
    """An axis-aligned box in world coordinates (metres).

    Attributes:
        lower: (x, y, z) minimum corner.
        upper: (x, y, z) maximum corner; strictly greater than ``lower`` on
            every axis.
    """

    lower: tuple[float, float, float]
    upper: tuple[float, float, float]

    def __post_init__(self) -> None:
        lower = _as_triple(self.lower, "lower")
        upper = _as_triple(self.upper, "upper")
        if not all(lo < hi for lo, hi in zip(lower, upper)):
            raise ValueError(f"lower must be < upper on every axis, got lower={lower}, upper={upper}")
        # Frozen: store the validated float tuples (lists, arrays become tuples).
        object.__setattr__(self, "lower", lower)
        object.__setattr__(self, "upper", upper)

    @property
    def size(self) -> tuple[float, float, float]:
        """Edge lengths (x, y, z) in metres."""
        return tuple(hi - lo for lo, hi in zip(self.lower, self.upper))  # type: ignore[return-value]

    def as_tensor(
        self, device: torch.device | str | None = None, dtype: torch.dtype = torch.float32
    ) -> torch.Tensor:
        """(2, 3) tensor: row 0 = lower, row 1 = upper."""
        return torch.tensor([self.lower, self.upper], dtype=dtype, device=device)

    def _corners_like(self, xyz: ArrayLike) -> tuple[ArrayLike, ArrayLike]:
        if isinstance(xyz, torch.Tensor):
            dtype = xyz.dtype if xyz.is_floating_point() else torch.float32
            both = self.as_tensor(xyz.device, dtype)
            return both[0], both[1]
        dtype = xyz.dtype if np.issubdtype(xyz.dtype, np.floating) else np.float64
        return np.asarray(self.lower, dtype=dtype), np.asarray(self.upper, dtype=dtype)

    def normalize(self, xyz: ArrayLike) -> ArrayLike:
        """Map points to [-1, 1] per axis (lower -> -1, upper -> +1).

        Args:
            xyz: (..., 3) world points in metres. Points outside the box map
                outside [-1, 1]; nothing is clipped.

        Returns:
            (..., 3) normalised coordinates, same type as the input.
        """
        _check_points(xyz, "xyz")
        lower, upper = self._corners_like(xyz)
        return 2.0 * (xyz - lower) / (upper - lower) - 1.0

    def denormalize(self, unit: ArrayLike) -> ArrayLike:
        """Inverse of :meth:`normalize`: (..., 3) in [-1, 1] -> world metres."""
        _check_points(unit, "unit")
        lower, upper = self._corners_like(unit)
        return (unit + 1.0) * 0.5 * (upper - lower) + lower

    def contains(self, xyz: ArrayLike) -> ArrayLike:
        """(...) bool mask: inside the closed box on every axis; NaN is outside."""
        _check_points(xyz, "xyz")
        lower, upper = self._corners_like(xyz)
        # Comparisons with NaN are False, so NaN points are never inside.
        inside = (xyz >= lower) & (xyz <= upper)
        return inside.all(-1) if isinstance(inside, torch.Tensor) else inside.all(axis=-1)

    def to_dict(self) -> dict[str, list[float]]:
        """JSON-friendly form: {"lower": [x, y, z], "upper": [x, y, z]}."""
        return {"lower": list(self.lower), "upper": list(self.upper)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "WorkspaceBounds":
        """Inverse of :meth:`to_dict`; rejects missing or unknown keys."""
        if not isinstance(data, Mapping):
            raise ValueError(f"workspace bounds must be a mapping, got {type(data).__name__}")
        keys = set(data)
        if keys != {"lower", "upper"}:
            raise ValueError(f"workspace bounds need exactly the keys 'lower' and 'upper', got {sorted(keys)}")
        return cls(lower=data["lower"], upper=data["upper"])


GNFACTOR_BOUNDS = WorkspaceBounds(lower=GNFACTOR_LOWER, upper=GNFACTOR_UPPER)
"""3D Diffuser Actor's PerAct/GNFactor RLBench workspace (after its 0.08 m buffer)."""
