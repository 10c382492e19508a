"""Pinhole camera geometry: depth images to world points and back.

The policy's ``pcd`` input is the world-frame XYZ of every pixel (method.md
§1, "from depth + camera intrinsics/extrinsics"); the data readers build it
with :func:`depth_to_world`, and :func:`project_to_pixels` is its inverse
(e.g. to find the gripper in an image or to check a reader).

Conventions (docs/contracts.md):

* OpenCV camera frame: x right, y down, z forward (into the scene).
* ``intrinsics`` is the 3x3 pinhole matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
  in pixels; ``extrinsics`` the 4x4 **camera-to-world** rigid transform.
* Pixel centres sit at integer coordinates: pixel (row v, column u) is the
  point (u, v) of the image plane, and the image spans [-0.5, W - 0.5] by
  [-0.5, H - 0.5]. A centred optical axis therefore has cx = (W - 1) / 2,
  cy = (H - 1) / 2 (see :func:`intrinsics_from_fovy`).
* ``depth`` is the metric z of the camera frame (distance along the optical
  axis, not along the ray), as MuJoCo's and CALVIN's depth renderers give it.
"""

from __future__ import annotations

import math

import torch

__all__ = ["depth_to_world", "project_to_pixels", "intrinsics_from_fovy", "pixel_grid"]


def _check_square(t: torch.Tensor, size: int, name: str) -> None:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dim() < 2 or tuple(t.shape[-2:]) != (size, size):
        raise ValueError(f"{name} must have shape (..., {size}, {size}), got {tuple(t.shape)}")
    if not t.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {t.dtype}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} contains NaN or inf values")


def _check_intrinsics(K: torch.Tensor) -> None:
    """Raise unless K is a pinhole matrix with positive focal lengths and no skew."""
    _check_square(K, 3, "intrinsics")
    tol = 1e-6
    zeros = torch.stack((K[..., 0, 1], K[..., 1, 0], K[..., 2, 0], K[..., 2, 1]), dim=-1)
    if bool((zeros.abs() > tol).any()) or bool(((K[..., 2, 2] - 1).abs() > tol).any()):
        raise ValueError(
            "intrinsics must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew, last row 0 0 1)"
        )
    if bool((K[..., 0, 0] <= 0).any()) or bool((K[..., 1, 1] <= 0).any()):
        raise ValueError("intrinsics must have positive focal lengths fx, fy")


def _check_extrinsics(T: torch.Tensor, atol: float = 1e-3) -> None:
    """Raise unless T is a rigid 4x4 transform (orthonormal, det +1, last row 0 0 0 1)."""
    _check_square(T, 4, "extrinsics")
    last = T[..., 3, :]
    expected = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=T.dtype, device=T.device)
    if bool(((last - expected).abs() > 1e-6).any()):
        raise ValueError("extrinsics must be rigid 4x4 transforms with last row [0, 0, 0, 1]")
    R = T[..., :3, :3].to(torch.float64)
    eye = torch.eye(3, dtype=torch.float64, device=T.device)
    ortho = float((R.transpose(-1, -2) @ R - eye).abs().max()) if R.numel() else 0.0
    if ortho > atol or (R.numel() and bool((torch.linalg.det(R) <= 0).any())):
        raise ValueError(
            f"extrinsics must have a rotation block (max |R^T R - I| = {ortho:.3g}, "
            f"allowed {atol:g}, det must be +1)"
        )


def intrinsics_from_fovy(
    fovy_deg: float,
    width: int,
    height: int,
    *,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Pinhole intrinsics of a camera with square pixels and a centred optical axis.

    The vertical field of view spans the full image height (edge to edge of
    the outer pixels), so fy = (H / 2) / tan(fovy / 2), fx = fy, and with
    integer pixel centres cx = (W - 1) / 2, cy = (H - 1) / 2. This matches
    MuJoCo's ``fovy``.

    Args:
        fovy_deg: vertical field of view in degrees, in (0, 180).
        width, height: image size in pixels.

    Returns:
        (3, 3) intrinsics.
    """
    if not (0.0 < float(fovy_deg) < 180.0) or not math.isfinite(float(fovy_deg)):
        raise ValueError(f"fovy_deg must be in (0, 180) degrees, got {fovy_deg}")
    for name, value in (("width", width), ("height", height)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive int, got {value!r}")
    focal = 0.5 * height / math.tan(math.radians(float(fovy_deg)) / 2.0)
    return torch.tensor(
        [[focal, 0.0, (width - 1) / 2.0], [0.0, focal, (height - 1) / 2.0], [0.0, 0.0, 1.0]],
        dtype=dtype,
        device=device,
    )


def pixel_grid(
    height: int, width: int, *, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel-centre coordinates (u, v), each (H, W): u = column, v = row."""
    v, u = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device),
        torch.arange(width, dtype=dtype, device=device),
        indexing="ij",
    )
    return u, v


def depth_to_world(depth: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor) -> torch.Tensor:
    """Back-project depth images to world-frame points.

    Leading dims of the three inputs broadcast against each other, so e.g.
    depth (T, ncam, H, W) works with intrinsics (ncam, 3, 3) and extrinsics
    (T, ncam, 4, 4).

    Args:
        depth: (..., H, W) metric z-depth in metres; <= 0, NaN or inf marks
            a pixel without depth.
        intrinsics: (..., 3, 3) pinhole matrices in pixels.
        extrinsics: (..., 4, 4) camera-to-world transforms.

    Returns:
        (..., 3, H, W) world xyz in metres; NaN at invalid pixels.

    Raises:
        ValueError: bad shapes, non-broadcastable leading dims, non-finite or
            malformed camera matrices.
    """
    if not isinstance(depth, torch.Tensor) or depth.dim() < 2 or not depth.is_floating_point():
        shape = tuple(depth.shape) if isinstance(depth, torch.Tensor) else type(depth).__name__
        raise ValueError(f"depth must be a floating-point tensor of shape (..., H, W), got {shape}")
    _check_intrinsics(intrinsics)
    _check_extrinsics(extrinsics)
    try:
        lead = torch.broadcast_shapes(depth.shape[:-2], intrinsics.shape[:-2], extrinsics.shape[:-2])
    except RuntimeError as err:
        raise ValueError(
            f"leading dims do not broadcast: depth {tuple(depth.shape)}, intrinsics "
            f"{tuple(intrinsics.shape)}, extrinsics {tuple(extrinsics.shape)}"
        ) from err
    height, width = depth.shape[-2:]
    dtype = torch.promote_types(depth.dtype, torch.float32)
    u, v = pixel_grid(height, width, dtype=dtype, device=depth.device)
    K = intrinsics.to(dtype)
    fx, fy = K[..., 0, 0, None, None], K[..., 1, 1, None, None]
    cx, cy = K[..., 0, 2, None, None], K[..., 1, 2, None, None]

    z = depth.to(dtype)
    invalid = ~torch.isfinite(z) | (z <= 0)
    z = torch.where(invalid, torch.nan, z)  # NaN propagates through the transform
    x_cam = (u - cx) * z / fx
    y_cam = (v - cy) * z / fy
    cam = torch.stack(torch.broadcast_tensors(x_cam, y_cam, z), dim=-3)  # (..., 3, H, W)

    T = extrinsics.to(dtype)
    rotation, translation = T[..., :3, :3], T[..., :3, 3]
    world = rotation @ cam.flatten(-2) + translation.unsqueeze(-1)  # (..., 3, H*W)
    return world.reshape(*lead, 3, height, width)


def project_to_pixels(
    xyz: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project world points into a camera's image.

    Args:
        xyz: (..., N, 3) world points in metres.
        intrinsics: (..., 3, 3) pinhole matrices.
        extrinsics: (..., 4, 4) camera-to-world transforms.

    Returns:
        uv: (..., N, 2) pixel coordinates (u = column, v = row; integer
            values are pixel centres). NaN where the point is not in front of
            the camera (z <= 0) or is itself non-finite.
        z: (..., N) camera-frame depth in metres (negative behind the camera).

    Raises:
        ValueError: bad shapes or malformed camera matrices.
    """
    if not isinstance(xyz, torch.Tensor) or xyz.dim() < 2 or xyz.shape[-1] != 3 or not xyz.is_floating_point():
        shape = tuple(xyz.shape) if isinstance(xyz, torch.Tensor) else type(xyz).__name__
        raise ValueError(f"xyz must be a floating-point tensor of shape (..., N, 3), got {shape}")
    _check_intrinsics(intrinsics)
    _check_extrinsics(extrinsics)
    dtype = torch.promote_types(xyz.dtype, torch.float32)
    T = extrinsics.to(dtype)
    rotation, translation = T[..., :3, :3], T[..., :3, 3]
    # World-to-camera is the rigid inverse: R^T (x - t).
    cam = (xyz.to(dtype) - translation.unsqueeze(-2)) @ rotation
    z = cam[..., 2]
    K = intrinsics.to(dtype)
    in_front = z > 0
    safe_z = torch.where(in_front, z, 1.0)
    u = K[..., 0, 0, None] * cam[..., 0] / safe_z + K[..., 0, 2, None]
    v = K[..., 1, 1, None] * cam[..., 1] / safe_z + K[..., 1, 2, None]
    uv = torch.stack((u, v), dim=-1)
    uv = torch.where(in_front.unsqueeze(-1), uv, torch.nan)
    return uv, z
