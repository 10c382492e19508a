"""The geometric branch: local point-cloud regions and their PointNet features (method.md §2b).

Pipeline for one observation (all batched, no Python loop over the batch):

1. flatten the XYZ images of all cameras, mark invalid points (non-finite, or outside the
   workspace box) and draw ``N'`` valid points uniformly at random (with repeats only when a
   cloud has fewer than ``N'`` valid points);
2. farthest point sampling picks ``K = N' / stride`` region centers;
3. each center groups its ``M`` nearest neighbours, as offsets from the center;
4. a light two-stage PointNet (shared MLP, max-pool, concat of the pooled feature, shared
   MLP, max-pool — Point-BERT's mini-PointNet) turns each group into ``f_k`` in R^{d_g}.

The PointNet also serves the ``patch_grid`` ablation (fixed 8×8 pixel windows instead of
FPS + kNN groups), which is why it accepts a validity mask over group members.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn
from torch.utils.checkpoint import checkpoint

from patchalign.geometry import farthest_point_sample, gather, k_nearest, random_valid_subset


class _MemberMax(torch.autograd.Function):
    """``x (..., M, D)`` -> ``(..., D)``: the max over members (dim -2), with autograd.

    On CPU ``max(dim)`` computes indices in a slow generic kernel (4.4 vs 0.25 ms forward on
    one (8, 128, 32, 128) training chunk here); ``amax``'s own backward takes four passes. This
    runs ``amax`` forward and sends each column's gradient to its maximal member in one
    comparison pass. Exact ties (duplicated points, all-masked groups) split the gradient
    evenly, as ``amax`` does; ``count_nonzero`` detects them for a fraction of a pass.
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        out = x.amax(dim=-2)
        ctx.save_for_backward(x, out)
        return out

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        x, out = ctx.saved_tensors
        hit = x == out.unsqueeze(-2)
        if torch.count_nonzero(hit) != out.numel():  # some column has several maximal members
            grad = grad / hit.to(grad.dtype).sum(dim=-2)  # (bf16 has ties in every chunk)
        return torch.where(hit, grad.unsqueeze(-2), 0)


def masked_max(x: torch.Tensor, mask: torch.Tensor | None, dim: int) -> torch.Tensor:
    """Max over ``dim`` of ``x (..., M, D)`` ignoring members where ``mask (..., M)`` is False.

    A group with no valid member gets zeros (its token is masked downstream anyway).
    """
    if dim not in (-2, x.dim() - 2):
        raise ValueError(f"masked_max reduces the member dim (-2) of (..., M, D), got dim={dim}")

    def reduce(t: torch.Tensor) -> torch.Tensor:
        return _MemberMax.apply(t) if t.requires_grad else t.amax(dim=-2)

    if mask is None:
        return reduce(x)
    filled = x.masked_fill(~mask.unsqueeze(-1), float("-inf"))
    out = reduce(filled)
    return torch.where(torch.isfinite(out), out, torch.zeros_like(out))


class MiniPointNet(nn.Module):
    """Two-stage mini-PointNet: ``offsets (B, G, M, 3)`` [+ ``mask (B, G, M)``] -> ``(B, G, d_g)``.

    The second stage's input is [pooled stage-1 feature, per-point stage-1 feature]; its first
    linear map is split into a per-group and a per-point part so the pooled feature is not
    copied to every point (same function, a fraction of the memory traffic).

    ``checkpoint_chunks > 1``: in training with autograd on, the groups are processed in that
    many chunks, each under activation checkpointing. Groups never interact, so the result and
    the gradients are the same; only one chunk's activations live at a time (they are most of
    a training step's memory).
    """

    def __init__(self, out_dim: int, hidden_dim: int = 64, checkpoint_chunks: int = 0):
        super().__init__()
        self.checkpoint_chunks = checkpoint_chunks
        self.stage1 = nn.Sequential(nn.Linear(3, hidden_dim), nn.GELU(), nn.Linear(hidden_dim, hidden_dim))
        self.stage2_group = nn.Linear(hidden_dim, 2 * hidden_dim, bias=False)
        self.stage2_point = nn.Linear(hidden_dim, 2 * hidden_dim)
        self.stage2 = nn.Sequential(nn.LayerNorm(2 * hidden_dim), nn.GELU(), nn.Linear(2 * hidden_dim, out_dim))

    def forward(self, offsets: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        groups = offsets.shape[1]
        if self.checkpoint_chunks > 1 and groups > 1 and self.training and torch.is_grad_enabled():
            size = -(-groups // self.checkpoint_chunks)
            pieces = [
                checkpoint(self._forward, offsets[:, i : i + size], None if mask is None else mask[:, i : i + size],
                           use_reentrant=False)
                for i in range(0, groups, size)
            ]
            return torch.cat(pieces, dim=1)
        return self._forward(offsets, mask)

    def forward_selected(
        self, selected: torch.Tensor, offsets_of: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        mask_of: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """Features ``(B, G, d_g)`` of the ``selected (B, G)`` groups; zeros elsewhere.

        The selected groups of all samples go through the PointNet as one flat batch (samples
        select different numbers: padding each to the batch's most would encode up to twice as
        many). ``offsets_of(sample, group)`` / ``mask_of(sample, group)`` return those groups'
        ``(n, M, 3)`` offsets / ``(n, M)`` member mask for index vectors ``(n,)``. Groups never
        interact, so each selected feature is the full computation's.
        """
        sample, group = selected.nonzero(as_tuple=True)  # (n,) each, sample-major
        empty = sample.numel() == 0
        if empty:  # still run the PointNet (on one group) so every process's graph reaches it (DDP)
            sample = group = selected.new_zeros(1, dtype=torch.long)
        mask = None if mask_of is None else mask_of(sample, group).unsqueeze(0)
        flat = self(offsets_of(sample, group).unsqueeze(0), mask).squeeze(0)  # (n, d_g)
        full = flat.new_zeros(*selected.shape, flat.shape[-1])
        return full.index_put((sample, group), flat * 0 if empty else flat)

    def _forward(self, offsets: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        h = self.stage1(offsets)  # (B, G, M, h)
        pooled = masked_max(h, mask, dim=-2)  # (B, G, h)
        h = self.stage2_point(h) + self.stage2_group(pooled).unsqueeze(-2)
        return masked_max(self.stage2(h), mask, dim=-2)


def flatten_cameras(images: torch.Tensor) -> torch.Tensor:
    """``(B, ncam, D, H, W)`` -> ``(B, ncam*H*W, D)`` (camera-major, then row-major pixels)."""
    b, d = images.shape[0], images.shape[2]
    return images.permute(0, 1, 3, 4, 2).reshape(b, -1, d)


@dataclass
class PointRegions:
    """Output of :class:`RegionEncoder` (positions normalised to the workspace box).

    Attributes:
        features: ``(B, K, d_g)`` region features f_k (the ``patchalign`` fusion encodes only
            the regions some patch is nearest to: the others may be zero).
        centers: ``(B, K, 3)`` region centers c_k.
        points: ``(B, N', 3)`` the downsampled cloud.
        groups: ``(B, K, M)`` indices into ``points`` of each region's members.
    """

    features: torch.Tensor
    centers: torch.Tensor
    points: torch.Tensor
    groups: torch.Tensor


class RegionEncoder(nn.Module):
    """Normalised cloud ``(B, N, 3)`` + validity ``(B, N)`` -> :class:`PointRegions`."""

    def __init__(self, *, num_points: int, num_regions: int, region_size: int, out_dim: int,
                 offset_scale: float, hidden_dim: int = 64, checkpoint_chunks: int = 0):
        super().__init__()
        self.num_points = num_points
        self.num_regions = num_regions
        self.region_size = region_size
        self.offset_scale = offset_scale
        self.pointnet = MiniPointNet(out_dim, hidden_dim, checkpoint_chunks)

    def group(
        self, xyz: torch.Tensor, valid: torch.Tensor, generators: list[torch.Generator] | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The parameter-free part: ``points (B, N', 3)``, ``centers (B, K, 3)``, ``groups (B, K, M)``.

        ``generators`` (one per sample) make the random subset a function of each sample's own
        seed, independent of batch composition (what exact DDP equivalence needs).
        """
        return self.from_indices(xyz, *self.group_indices(xyz, valid, generators))

    def group_indices(
        self, xyz: torch.Tensor, valid: torch.Tensor, generators: list[torch.Generator] | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """What :meth:`group` computes, as indices (what a per-frame cache stores).

        Returns:
            ``keep (B, N')`` into the ``N`` input points, ``centers (B, K)`` into the ``N'``
            kept points and ``groups (B, K, M)`` into them too.
        """
        with torch.no_grad():
            xyz = xyz.float()
            if generators is not None:
                keep = torch.cat([
                    random_valid_subset(valid[i : i + 1], self.num_points, generator=g)
                    for i, g in enumerate(generators)
                ])
            else:
                # Training draws a fresh random subset each time (an augmentation); evaluation
                # uses a fixed draw so a prediction is a deterministic function of the input.
                generator = None
                if not self.training:
                    generator = torch.Generator(device=xyz.device).manual_seed(0)
                keep = random_valid_subset(valid, self.num_points, generator=generator)
            points = gather(xyz, keep)
            centers_idx = farthest_point_sample(points, self.num_regions, start="any")
            groups = k_nearest(gather(points, centers_idx), points, self.region_size)
        return keep, centers_idx, groups

    def from_indices(
        self, xyz: torch.Tensor, keep: torch.Tensor, centers: torch.Tensor, groups: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`group`'s output from :meth:`group_indices`' (cached or just computed)."""
        if keep.shape[1] != self.num_points or centers.shape[1] != self.num_regions or groups.shape[2] != self.region_size:
            raise ValueError(
                f"region indices of shape keep {tuple(keep.shape)}, centers {tuple(centers.shape)}, groups "
                f"{tuple(groups.shape)} do not fit num_points={self.num_points}, num_regions={self.num_regions}, "
                f"region_size={self.region_size}")
        with torch.no_grad():
            points = gather(xyz.float(), keep.long())
            return points, gather(points, centers.long()), groups.long()

    def encode(
        self, points: torch.Tensor, centers: torch.Tensor, groups: torch.Tensor, needed: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Region features ``(B, K, d_g)`` of :meth:`group`'s output.

        Args:
            needed: ``(B, K)`` bool, or ``None`` (all). With it, the PointNet runs over the
                needed regions only (:meth:`MiniPointNet.forward_selected`); the others are
                zero. Each region's feature depends on its own members only, so what a consumer
                reads of the needed regions is what the full computation gives.
        """
        if needed is None:
            return self.pointnet((gather(points, groups) - centers.unsqueeze(-2)) * self.offset_scale)
        if needed.shape != groups.shape[:2]:
            raise ValueError(f"needed {tuple(needed.shape)} does not match the groups' (B, K) {tuple(groups.shape[:2])}")

        def offsets_of(sample: torch.Tensor, region: torch.Tensor) -> torch.Tensor:
            members = groups[sample, region]  # (n, M)
            return (points[sample.unsqueeze(-1), members] - centers[sample, region].unsqueeze(-2)) * self.offset_scale

        return self.pointnet.forward_selected(needed, offsets_of)

    def forward(
        self, xyz: torch.Tensor, valid: torch.Tensor, generators: list[torch.Generator] | None = None,
        indices: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
    ) -> PointRegions:
        """``indices``: precomputed :meth:`group_indices` output (then ``valid`` and
        ``generators`` are not used)."""
        if indices is not None:
            points, centers, groups = self.from_indices(xyz, *indices)
        else:
            points, centers, groups = self.group(xyz, valid, generators)
        features = self.encode(points, centers, groups)
        return PointRegions(features=features, centers=centers, points=points, groups=groups)


def window_groups(pcd_norm: torch.Tensor, valid: torch.Tensor, stride: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Fixed pixel windows of the ``patch_grid`` ablation (paper Ex0).

    Args:
        pcd_norm: ``(B, ncam, 3, H, W)`` normalised xyz.
        valid: ``(B, ncam, H, W)`` validity.
        stride: window side in pixels (the patch stride, 8).

    Returns:
        ``members (B, ncam*h*w, stride*stride, 3)`` the window's points and
        ``mask (B, ncam*h*w, stride*stride)``; windows ordered like the patch tokens
        (camera-major, then row-major patches), members row-major inside the window.
    """
    b, ncam, _, height, width = pcd_norm.shape
    h, w = height // stride, width // stride
    x = pcd_norm.reshape(b, ncam, 3, h, stride, w, stride).permute(0, 1, 3, 5, 4, 6, 2)
    m = valid.reshape(b, ncam, h, stride, w, stride).permute(0, 1, 2, 4, 3, 5)
    return x.reshape(b, ncam * h * w, stride * stride, 3), m.reshape(b, ncam * h * w, stride * stride)


def window_offsets(members: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Offsets of window members from their valid mean ``(B, P, S, 3)`` and that mean ``(B, P, 3)``."""
    weights = mask.unsqueeze(-1).to(members.dtype)
    safe = torch.where(mask.unsqueeze(-1), members, torch.zeros_like(members))
    mean = safe.sum(dim=-2) / weights.sum(dim=-2).clamp(min=1)
    offsets = torch.where(mask.unsqueeze(-1), members - mean.unsqueeze(-2), torch.zeros_like(members))
    return offsets, mean


__all__ = [
    "MiniPointNet", "PointRegions", "RegionEncoder", "flatten_cameras", "masked_max",
    "window_groups", "window_offsets",
]
