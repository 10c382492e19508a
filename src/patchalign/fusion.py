"""Scene tokens: the one switch between PatchAlign and its ablations (paper §III-D, Table III).

Every variant starts from the same two things: CLIP patch features ``F_ij`` with their 3D
positions ``p_ij`` (the XYZ image matched to the feature grid), and — for the variants that
use geometry — the point cloud. They differ only in how geometry enters:

================  =============================  ============================================
``fusion``         representation                 fusion
================  =============================  ============================================
baseline           none                           RGB patch tokens only (3D Diffuser Actor)
patch_grid (Ex0)   fixed 8×8 pixel windows        window PointNet feature concatenated to patch
global_token (Ex1) FPS + kNN regions              max-pooled feature = one token at the gripper
global_injection   FPS + kNN regions              max-pooled feature handed to the action expert
patchalign         FPS + kNN regions              t_ij = [F_ij || f_k*], k* = nearest center
================  =============================  ============================================

The nearest-center assignment is computed once, here, by :func:`assign_patches_to_regions`;
the visualisation reads it from :class:`SceneTokens` rather than recomputing it.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from patchalign.configuration import PolicyConfig
from patchalign.encoders.regions import (
    MiniPointNet,
    PointRegions,
    RegionEncoder,
    flatten_cameras,
    window_groups,
    window_offsets,
)
from patchalign.geometry import k_nearest


def patch_positions(
    pcd: torch.Tensor, valid: torch.Tensor, stride: int, mode: str = "masked_mean", *,
    front_margin: float = 0.03, metres_per_unit: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """3D position of every patch: the XYZ image matched to the feature grid.

    Args:
        pcd: ``(B, ncam, 3, H, W)`` xyz (any frame; NaN where invalid).
        valid: ``(B, ncam, H, W)`` bool.
        stride: pixels per patch side.
        mode: ``masked_mean`` (mean of the window's valid pixels), ``nearest`` (the pixel at the
            window centre), ``bilinear`` (3DDA's resize, invalid pixels replaced by the window
            mean first so they cannot leak in), ``front`` (mean of the window's valid pixels
            within ``front_margin`` of its pixel nearest to the camera: a small object in front
            of the table keeps its own position instead of being averaged into the table's;
            the camera centre comes from the XYZ image itself, :func:`camera_centres`; a camera
            whose centre cannot be recovered falls back to ``masked_mean``).
        front_margin: ``front`` only: depth margin in metres.
        metres_per_unit: ``front`` only: ``(3,)`` metres per unit of ``pcd`` along each axis
            (half the workspace extent for normalised xyz); ``None``: ``pcd`` is in metres.

    Returns:
        ``xyz (B, ncam*h*w, 3)`` and ``valid (B, ncam*h*w)``; a patch is valid when its window
        has at least one valid pixel (``nearest``: when the centre pixel is valid). Invalid
        patches get xyz 0 (never NaN, so no NaN can reach attention).
    """
    mean, patch_valid = window_means(pcd, valid, stride)
    if mode == "masked_mean":
        return mean, patch_valid
    members, mask = window_groups(pcd, valid, stride)
    if mode == "nearest":
        centre = (stride // 2) * stride + stride // 2
        xyz = torch.where(mask[..., centre, None], members[..., centre, :], torch.zeros_like(mean))
        patch_valid = mask[..., centre]
    elif mode == "front":
        xyz = _front_mean(pcd, valid, members, mask, mean, front_margin, metres_per_unit)
    elif mode == "bilinear":
        b, ncam, _, height, width = pcd.shape
        h, w = height // stride, width // stride
        fill = mean.reshape(b, ncam, h, w, 3).permute(0, 1, 4, 2, 3)
        fill = fill.repeat_interleave(stride, dim=-2).repeat_interleave(stride, dim=-1)
        filled = torch.where(valid.unsqueeze(2), pcd, fill).flatten(0, 1)
        xyz = F.interpolate(filled, size=(h, w), mode="bilinear", align_corners=False)
        xyz = xyz.reshape(b, ncam, 3, h, w).permute(0, 1, 3, 4, 2).reshape(b, ncam * h * w, 3)
    else:
        xyz = mean
    xyz = torch.where(patch_valid.unsqueeze(-1), xyz, torch.zeros_like(xyz))
    return xyz, patch_valid


def window_means(pcd: torch.Tensor, valid: torch.Tensor, stride: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean of each window's valid pixels: ``(B, ncam, 3, H, W), (B, ncam, H, W)`` ->
    ``xyz (B, ncam*h*w, 3)`` (0 for a window without one) and ``valid (B, ncam*h*w)``.

    Sums the windows where the images lie (a view, no copy); gathering every window's members
    first (:func:`window_groups`) costs a strided copy of the whole cloud per call.
    """
    b, ncam, _, height, width = pcd.shape
    h, w = height // stride, width // stride
    safe = torch.where(valid.unsqueeze(2), pcd, 0.0)
    total = safe.reshape(b, ncam, 3, h, stride, w, stride).sum(dim=(4, 6))  # (B, ncam, 3, h, w)
    count = valid.reshape(b, ncam, h, stride, w, stride).sum(dim=(3, 5))  # (B, ncam, h, w)
    mean = total / count.clamp(min=1).unsqueeze(2).to(total.dtype)
    return mean.permute(0, 1, 3, 4, 2).reshape(b, ncam * h * w, 3), (count > 0).reshape(b, ncam * h * w)


def _front_mean(pcd: torch.Tensor, valid: torch.Tensor, members: torch.Tensor, mask: torch.Tensor,
                mean: torch.Tensor, margin: float, metres_per_unit: torch.Tensor | None) -> torch.Tensor:
    """``front`` patch positions ``(B, P, 3)`` (see :func:`patch_positions`)."""
    ncam = pcd.shape[1]
    centres, ok = camera_centres(pcd, valid)  # (B, ncam, 3), (B, ncam)
    per_patch = members.shape[1] // ncam
    centre = centres.repeat_interleave(per_patch, dim=1).unsqueeze(-2)  # (B, P, 1, 3)
    offset = members - centre.to(members.dtype)
    if metres_per_unit is not None:
        offset = offset * metres_per_unit.to(offset)
    dist = torch.where(mask, offset.norm(dim=-1), torch.full_like(offset[..., 0], float("inf")))
    front = mask & (dist <= dist.amin(dim=-1, keepdim=True) + margin)
    front_mean = torch.where(front.unsqueeze(-1), members, torch.zeros_like(members)).sum(-2)
    front_mean = front_mean / front.sum(-1, keepdim=True).clamp(min=1).to(members.dtype)
    use = ok.repeat_interleave(per_patch, dim=1).unsqueeze(-1)
    return torch.where(use, front_mean, mean)


@functools.lru_cache(maxsize=8)
def _pixel_priority(n: int) -> torch.Tensor:
    """A fixed pseudo-random priority per pixel ``(n,)`` float64: the resectioning subset spreads
    over the image and does not depend on the global RNG (drawn once per image size)."""
    return torch.rand(n, generator=torch.Generator().manual_seed(0), dtype=torch.float64)


def camera_centres(pcd: torch.Tensor, valid: torch.Tensor, max_points: int = 2048) -> tuple[torch.Tensor, torch.Tensor]:
    """Each camera's optical centre, recovered from its XYZ image alone (camera resectioning).

    A pinhole camera maps the world point of pixel (u, v) to (u, v): the 3x4 projection matrix
    is the null vector of the classic direct linear transform over (pixel, point) pairs (with
    Hartley's normalisation), and the centre is that matrix's null point. Any affine map of the
    world (e.g. the workspace normalisation) keeps a pinhole a pinhole, so ``pcd`` may be in
    metres or normalised; resizing and cropping the image (augmentation) do too.

    Args:
        pcd: ``(B, ncam, 3, H, W)`` xyz of each pixel.
        valid: ``(B, ncam, H, W)`` bool.
        max_points: pixels used per camera (a fixed pseudo-random subset of the valid ones).

    Returns:
        ``centres (B, ncam, 3)`` in the frame of ``pcd`` and ``ok (B, ncam)``: False where the
        centre is not determined (fewer than 12 valid pixels, or all of them on one plane, where
        the transform has no unique solution); ``centres`` is 0 there.
    """
    b, ncam, _, height, width = pcd.shape
    n = height * width
    k = min(max_points, n)
    x = pcd.flatten(3).transpose(2, 3).reshape(b * ncam, n, 3).double()
    m = valid.reshape(b * ncam, n)
    priority = _pixel_priority(n).to(pcd.device)
    pick = torch.where(m, priority + 1.0, torch.zeros_like(priority)).topk(k, dim=1).indices  # (R, k)
    w = torch.gather(m, 1, pick).double()  # 0 for the invalid pixels a sparse image had to take
    points = torch.gather(x, 1, pick.unsqueeze(-1).expand(-1, -1, 3))
    points = torch.where(w.bool().unsqueeze(-1), points, torch.zeros_like(points))
    rows, cols = pick // width, pick % width
    pixels = torch.stack([cols, rows], dim=-1).double() + 0.5
    count = w.sum(1, keepdim=True).clamp(min=1)
    # Hartley normalisation: centroid at 0, mean distance sqrt(3) (points) and sqrt(2) (pixels).
    p_mean = (points * w.unsqueeze(-1)).sum(1, keepdim=True) / count.unsqueeze(-1)
    p_scale = 3 ** 0.5 / (((points - p_mean).norm(dim=-1) * w).sum(1, keepdim=True) / count).clamp(min=1e-12)
    q_mean = (pixels * w.unsqueeze(-1)).sum(1, keepdim=True) / count.unsqueeze(-1)
    q_scale = 2 ** 0.5 / (((pixels - q_mean).norm(dim=-1) * w).sum(1, keepdim=True) / count).clamp(min=1e-12)
    X = torch.cat([(points - p_mean) * p_scale.unsqueeze(-1), torch.ones_like(points[..., :1])], dim=-1)  # (R, k, 4)
    q = (pixels - q_mean) * q_scale.unsqueeze(-1)
    zero = torch.zeros_like(X)
    a = torch.cat([
        torch.cat([X, zero, -q[..., :1] * X], dim=-1),
        torch.cat([zero, X, -q[..., 1:] * X], dim=-1),
    ], dim=1) * torch.cat([w, w], dim=1).unsqueeze(-1)  # (R, 2k, 12)
    _, s, vh = torch.linalg.svd(a, full_matrices=False)
    projection = vh[:, -1].reshape(-1, 3, 4)
    # Centre C: P [C; 1] = 0, i.e. M C = -p4.
    M, p4 = projection[..., :3], projection[..., 3:]
    det = torch.linalg.det(M)
    solvable = det.abs() > 1e-9
    safe_M = torch.where(solvable[:, None, None], M, torch.eye(3, dtype=M.dtype, device=M.device))
    c = torch.linalg.solve(safe_M, -p4).squeeze(-1)
    centres = c / p_scale + p_mean.squeeze(1)
    # Points on one plane leave more than one null direction: the two smallest singular values
    # are then both ~0 relative to the largest.
    determined = s[:, -2] > 1e-6 * s[:, 0]
    ok = (w.sum(1) >= 12) & solvable & determined & torch.isfinite(centres).all(-1)
    centres = torch.where(ok.unsqueeze(-1), centres, torch.zeros_like(centres))
    return centres.to(pcd.dtype).reshape(b, ncam, 3), ok.reshape(b, ncam)


def region_cloud(pcd: torch.Tensor, region_valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The cloud the region branch samples: ``(B, ncam, 3, H, W), (B, ncam, H, W)`` ->
    ``points (B, ncam*H*W, 3)``, ``valid (B, ncam*H*W)`` (the order region indices refer to)."""
    return flatten_cameras(pcd), flatten_cameras(region_valid.unsqueeze(2)).squeeze(-1)


def assign_patches_to_regions(patch_xyz: torch.Tensor, centers: torch.Tensor) -> torch.Tensor:
    """k* = argmin_k ||p_ij - c_k|| for every patch: ``(B, P, 3), (B, K, 3) -> (B, P)``."""
    return k_nearest(patch_xyz.float(), centers.float(), 1)[..., 0]


@dataclass
class SceneTokens:
    """What the action expert receives from the scene (positions normalised to the workspace).

    Attributes:
        tokens: ``(B, S, C)`` scene tokens.
        xyz: ``(B, S, 3)`` their 3D positions (rotary attention and context sampling use them).
        valid: ``(B, S)`` False for tokens without geometry (masked out of attention).
        injected: ``(B, C)`` global geometry feature for ``global_injection``, else None.
        regions: the :class:`PointRegions` when the variant builds them (for visualisation).
        patch_region: ``(B, P)`` nearest region of each patch (``patchalign`` only).
    """

    tokens: torch.Tensor
    xyz: torch.Tensor
    valid: torch.Tensor
    injected: torch.Tensor | None = None
    regions: PointRegions | None = None
    patch_region: torch.Tensor | None = None


class SceneFusion(nn.Module):
    """Patch features + point cloud -> :class:`SceneTokens`, per ``config.fusion``."""

    def __init__(self, config: PolicyConfig):
        super().__init__()
        self.variant = config.fusion
        self.stride = config.patch_stride
        c, dg = config.embedding_dim, config.region_dim
        if config.uses_regions:
            self.regions = RegionEncoder(
                num_points=config.num_points, num_regions=config.num_regions,
                region_size=config.region_size, out_dim=dg, offset_scale=config.region_offset_scale,
                hidden_dim=config.region_hidden_dim, checkpoint_chunks=config.pointnet_checkpoint_chunks,
            )
        if self.variant == "patch_grid":
            self.window_pointnet = MiniPointNet(dg, config.region_hidden_dim,
                                                checkpoint_chunks=config.pointnet_checkpoint_chunks)
            self.window_offset_scale = config.region_offset_scale
        if self.variant in ("patchalign", "patch_grid"):
            self.project = nn.Linear(c + dg, c)
        if self.variant in ("global_token", "global_injection"):
            self.global_project = nn.Linear(dg, c)

    def forward(
        self,
        patch_features: torch.Tensor,
        patch_xyz: torch.Tensor,
        patch_valid: torch.Tensor,
        pcd: torch.Tensor,
        pixel_valid: torch.Tensor,
        gripper_xyz: torch.Tensor,
        generators: list[torch.Generator] | None = None,
        region_valid: torch.Tensor | None = None,
        region_indices: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
    ) -> SceneTokens:
        """
        Args:
            patch_features: ``(B, P, C)`` CLIP pyramid features, P = ncam·h·w.
            patch_xyz / patch_valid: ``(B, P, 3)`` / ``(B, P)`` from :func:`patch_positions`.
            pcd: ``(B, ncam, 3, H, W)`` normalised xyz; pixel_valid ``(B, ncam, H, W)``.
            gripper_xyz: ``(B, 3)`` normalised current end-effector position.
            generators: optional per-sample RNGs for the random point subset.
            region_valid: ``(B, ncam, H, W)`` the pixels the point branch (regions, patch-grid
                windows) may use, a subset of ``pixel_valid``; ``None`` = ``pixel_valid``.
            region_indices: ``(keep (B, N'), centers (B, K), groups (B, K, M))``, the point
                subset, FPS centres and kNN groups precomputed for these frames
                (:meth:`RegionEncoder.group_indices` over the flattened cloud), or ``None``.
        """
        if region_valid is None:
            region_valid = pixel_valid
        if self.variant == "baseline":
            return SceneTokens(patch_features, patch_xyz, patch_valid)

        if self.variant == "patch_grid":
            members, mask = window_groups(pcd, region_valid, self.stride)
            offsets, _ = window_offsets(members, mask)
            # A window without a valid member has a zero feature (masked_max): encode the others
            # alone (on Meta-World frames most windows lie on the table, below region_min_z).
            window_features = self.window_pointnet.forward_selected(
                mask.any(dim=-1), lambda s, w: offsets[s, w] * self.window_offset_scale, lambda s, w: mask[s, w])
            tokens = self.project(torch.cat([patch_features, window_features.to(patch_features.dtype)], -1))
            return SceneTokens(tokens, patch_xyz, patch_valid)

        points, point_valid = region_cloud(pcd, region_valid)

        if self.variant == "patchalign":
            if region_indices is not None:
                cloud, centers, groups = self.regions.from_indices(points, *region_indices)
            else:
                cloud, centers, groups = self.regions.group(points, point_valid, generators)
            nearest = assign_patches_to_regions(patch_xyz, centers)
            # Only the regions some patch is nearest to are ever read: encode those alone
            # (every patch counts, valid or not, so the tokens are exactly the full computation's).
            needed = torch.zeros(centers.shape[:2], dtype=torch.bool, device=centers.device)
            needed.scatter_(1, nearest, True)
            regions = PointRegions(features=self.regions.encode(cloud, centers, groups, needed),
                                   centers=centers, points=cloud, groups=groups)
            matched = torch.gather(
                regions.features, 1, nearest.unsqueeze(-1).expand(-1, -1, regions.features.shape[-1])
            )
            tokens = self.project(torch.cat([patch_features, matched.to(patch_features.dtype)], -1))
            return SceneTokens(tokens, patch_xyz, patch_valid, regions=regions, patch_region=nearest)

        regions = self.regions(points, point_valid, generators, indices=region_indices)
        pooled = self.global_project(regions.features.amax(dim=1))  # (B, C)
        if self.variant == "global_token":
            tokens = torch.cat([patch_features, pooled.unsqueeze(1).to(patch_features.dtype)], 1)
            xyz = torch.cat([patch_xyz, gripper_xyz.unsqueeze(1).to(patch_xyz.dtype)], 1)
            valid = torch.cat([patch_valid, patch_valid.new_ones(patch_valid.shape[0], 1)], 1)
            return SceneTokens(tokens, xyz, valid, regions=regions)
        return SceneTokens(patch_features, patch_xyz, patch_valid, injected=pooled, regions=regions)
