"""Training augmentation: 3D Diffuser Actor's joint random rescale of RGB and XYZ, and a
rigid translation of the whole scene (:func:`translate_poses`, ``data.augment_translate``).

Method spec section 6: each sample's camera images are rescaled by a factor
s ~ U[0.75, 1.25] and cropped (s > 1) or padded (s < 1) back to their size,
the RGB image and the per-pixel xyz image with the *same* s and the same
crop, so that each pixel's colour and 3D position stay paired. The world xyz
values themselves are not changed: the augmentation moves and resamples
pixels, it does not scale the scene.

Unlike 3DDA (which resized the xyz image bilinearly and so invented points
between a foreground object and the background behind it), the xyz image is
resized by nearest neighbour: every output point is a real measured point,
invalid (NaN) pixels stay invalid, and padding is NaN (invalid) too.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F

# 3DDA's range.
DEFAULT_SCALE_RANGE = (0.75, 1.25)


def rescale_rgb_pcd(
    rgb: torch.Tensor, pcd: torch.Tensor, scales: torch.Tensor | Sequence[float]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rescale each sample's images by its own factor, then crop/pad back.

    Args:
        rgb: ``(B, ncam, 3, H, W)`` float images.
        pcd: ``(B, ncam, 3, H, W)`` world xyz (m), NaN = invalid.
        scales: ``(B,)`` positive factors; all cameras of a sample share one.

    Returns:
        ``(B, ncam, 3, H, W)`` rgb (bilinear; padding 0) and pcd (nearest;
        padding NaN), both centre-cropped or centre-padded to (H, W).
    """
    _check_pair(rgb, pcd)
    scales = torch.as_tensor(scales, dtype=torch.float64).reshape(-1)
    if scales.shape[0] != rgb.shape[0]:
        raise ValueError(f"scales: expected {rgb.shape[0]} factors (one per sample), got {scales.shape[0]}")
    if not torch.isfinite(scales).all() or (scales <= 0).any():
        raise ValueError(f"scales must be finite and > 0, got {scales.tolist()}")
    out_rgb, out_pcd = [], []
    for b in range(rgb.shape[0]):
        r, p = _rescale_one(rgb[b], pcd[b], float(scales[b]))
        out_rgb.append(r)
        out_pcd.append(p)
    return torch.stack(out_rgb), torch.stack(out_pcd)


def random_rescale(
    rgb: torch.Tensor,
    pcd: torch.Tensor,
    *,
    scale_range: tuple[float, float] = DEFAULT_SCALE_RANGE,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`rescale_rgb_pcd` with factors drawn from ``U[scale_range]``.

    Args:
        rgb, pcd: ``(B, ncam, 3, H, W)`` as in :func:`rescale_rgb_pcd`.
        scale_range: (low, high) of the uniform factor distribution.
        generator: torch generator for reproducible draws.

    Returns:
        The rescaled (rgb, pcd).
    """
    low, high = _check_range(scale_range)
    u = torch.rand(rgb.shape[0], generator=generator, dtype=torch.float64)
    return rescale_rgb_pcd(rgb, pcd, low + (high - low) * u)


@dataclass
class RandomRescale:
    """The augmentation as a batch transform (a config-friendly wrapper).

    Attributes:
        scale_range: (low, high) of the factor (3DDA: (0.75, 1.25)).
    """

    scale_range: tuple[float, float] = DEFAULT_SCALE_RANGE

    def __post_init__(self) -> None:
        self.scale_range = _check_range(self.scale_range)

    def __call__(self, batch: dict[str, Any], generator: torch.Generator | None = None) -> dict[str, Any]:
        """Return a copy of ``batch`` with ``rgb`` and ``pcd`` rescaled jointly."""
        rgb, pcd = random_rescale(batch["rgb"], batch["pcd"], scale_range=self.scale_range, generator=generator)
        return {**batch, "rgb": rgb, "pcd": pcd}


def _rescale_one(rgb: torch.Tensor, pcd: torch.Tensor, scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``(ncam, 3, H, W)`` pair of one sample."""
    h, w = rgb.shape[-2:]
    size = (max(1, round(h * scale)), max(1, round(w * scale)))
    if size == (h, w):
        return rgb, pcd
    # Bilinear and nearest-exact both map output pixel centres to input pixel
    # centres the same way, so colour and xyz stay aligned after resizing.
    r = F.interpolate(rgb, size=size, mode="bilinear", align_corners=False)
    p = F.interpolate(pcd, size=size, mode="nearest-exact")
    return _fit(r, h, w, 0.0), _fit(p, h, w, float("nan"))


def _fit(image: torch.Tensor, h: int, w: int, fill: float) -> torch.Tensor:
    """Centre-crop or centre-pad ``(..., H', W')`` to ``(..., h, w)``."""
    out = image
    for dim, target in ((-2, h), (-1, w)):
        size = out.shape[dim]
        if size > target:
            out = out.narrow(dim, (size - target) // 2, target)
        elif size < target:
            before = (target - size) // 2
            after = target - size - before
            pad = (0, 0, before, after) if dim == -2 else (before, after)
            out = F.pad(out, pad, value=fill)
    return out.contiguous()


def _check_pair(rgb: torch.Tensor, pcd: torch.Tensor) -> None:
    if rgb.ndim != 5 or rgb.shape[2] != 3:
        raise ValueError(f"rgb: expected (B, ncam, 3, H, W), got {tuple(rgb.shape)}")
    if pcd.shape != rgb.shape:
        raise ValueError(f"pcd: expected the shape of rgb {tuple(rgb.shape)}, got {tuple(pcd.shape)}")
    if not rgb.is_floating_point() or not pcd.is_floating_point():
        raise ValueError(f"rgb and pcd must be float tensors, got {rgb.dtype} and {pcd.dtype}")


def _check_range(scale_range: Sequence[float]) -> tuple[float, float]:
    low, high = (float(v) for v in scale_range)
    if not 0 < low <= high:
        raise ValueError(f"scale_range must satisfy 0 < low <= high, got {tuple(scale_range)}")
    return low, high


def translation_offsets(seeds: Sequence[int], half_range: Sequence[float]) -> torch.Tensor:
    """One offset per sample, uniform in ``[-half_range, half_range]`` per axis (metres).

    Args:
        seeds: ``(B,)`` per-sample seeds (the trainer's ``sample_seed``): a sample's offset does
            not depend on its batch, so resumed and sharded runs draw the same ones.
        half_range: ``(3,)`` non-negative half-widths of x, y, z.

    Returns:
        ``(B, 3)`` float32 offsets.
    """
    half = torch.as_tensor([float(v) for v in half_range], dtype=torch.float64)
    if half.shape != (3,) or not torch.isfinite(half).all() or (half < 0).any():
        raise ValueError(f"half_range must be three finite values >= 0 (x, y, z metres), got {list(half_range)}")
    u = torch.stack([torch.rand(3, generator=torch.Generator().manual_seed(int(s)), dtype=torch.float64)
                     for s in seeds])
    return ((2 * u - 1) * half).float()


def translate_poses(batch: dict[str, Any], offsets: torch.Tensor) -> dict[str, Any]:
    """Move the gripper history and the target by each sample's offset; the scene moves with them.

    The point cloud itself is left as observed and the offsets are stored as ``scene_shift``: the
    policy applies them after its workspace crop and table cut (``scene_geometry``), so what is
    cropped does not depend on the offset and the frozen-feature and region caches stay valid.
    The relative target (target minus current pose) is unchanged; what changes is every absolute
    position the model sees, so it cannot key its motion on where in the workspace things are.

    Args:
        batch: with ``gripper_history (B, n, 8)`` and optionally ``action (B, L, 8)``.
        offsets: ``(B, 3)`` metres.

    Returns:
        A copy of ``batch`` with the positions (columns 0:3) moved and ``scene_shift (B, 3)``.
    """
    history = batch["gripper_history"]
    if offsets.shape != (history.shape[0], 3):
        raise ValueError(f"offsets: expected ({history.shape[0]}, 3), got {tuple(offsets.shape)}")
    if "scene_shift" in batch:
        raise ValueError("batch is already translated (it has 'scene_shift')")
    out = {**batch, "scene_shift": offsets.to(history.dtype)}
    for key in ("gripper_history", "action"):
        if key in batch:
            poses = batch[key].clone()
            poses[..., :3] += offsets.to(poses.dtype)[:, None, :]
            out[key] = poses
    return out
