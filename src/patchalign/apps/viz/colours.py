"""Colours of the figures: a fixed colour per region / window id, patch and point colourings."""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence

import numpy as np


log = logging.getLogger(__name__)

INVALID_COLOUR = (0.6, 0.6, 0.6)
"""Grey of patches without a valid point and of points in no region group (RGB in [0, 1]).
:func:`id_colours` never produces a grey (its saturation is at least 0.5)."""


INVALID_COLOUR = (0.6, 0.6, 0.6)
"""Grey of patches without a valid point and of points in no region group (RGB in [0, 1]).
:func:`id_colours` never produces a grey (its saturation is at least 0.5)."""

# Golden-ratio hue steps spread any run of consecutive ids around the colour wheel; three
# saturation and three value levels (cycled with the id) separate ids whose hues come close.
_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0
_SATURATIONS = (0.95, 0.7, 0.5)
_VALUES = (0.95, 0.78, 0.6)
# The Ex0 windows get colours from another stretch of the same sequence, so that window w and
# region w (unrelated things) do not share a colour across figures (c) and (d).
_GRID_ID_OFFSET = 100_003


# --------------------------------------------------------------------------- pure mappings
def id_colours(ids: np.ndarray | Sequence[int]) -> np.ndarray:
    """Fixed categorical colour of each non-negative id: ``(...,)`` int -> ``(..., 3)`` RGB in [0, 1].

    The colour depends on the id only (not on how many ids there are), so a region keeps its
    colour from one figure to the next. Ids 0..2047 (and the Ex0 window ids) give pairwise
    distinct 8-bit colours, more than the K <= 1024 regions of the paper's setups.
    """
    ids = np.asarray(ids)
    if ids.size and not np.issubdtype(ids.dtype, np.integer):
        raise TypeError(f"ids must be integers, got dtype {ids.dtype}")
    ids = ids.astype(np.int64)
    if ids.size and ids.min() < 0:
        raise ValueError(f"ids must be >= 0, got min {int(ids.min())}")
    hue = np.mod(ids * _GOLDEN + 0.05, 1.0)
    sat = np.asarray(_SATURATIONS)[ids % 3]
    val = np.asarray(_VALUES)[(ids // 3) % 3]
    return _hsv_to_rgb(hue, sat, val)


def _hsv_to_rgb(h: np.ndarray, s: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Vectorised HSV -> RGB, all in [0, 1]: ``(...,) x3 -> (..., 3)``."""
    sector = np.floor(h * 6.0).astype(np.int64) % 6
    f = h * 6.0 - np.floor(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    table = np.stack([
        np.stack([v, t, p], -1), np.stack([q, v, p], -1), np.stack([p, v, t], -1),
        np.stack([p, q, v], -1), np.stack([t, p, v], -1), np.stack([v, p, q], -1),
    ], axis=-2)  # (..., 6, 3)
    return np.take_along_axis(table, sector[..., None, None], axis=-2)[..., 0, :]


def patch_colour_image(
    patch_region: np.ndarray,
    valid: np.ndarray | None,
    grid_hw: tuple[int, int],
    stride: int = 8,
    *,
    invalid_colour: tuple[float, float, float] = INVALID_COLOUR,
    id_offset: int = 0,
) -> np.ndarray:
    """Paint every patch with the colour of its id.

    Args:
        patch_region: ``(h*w,)`` or ``(h, w)`` int id of each patch (row-major), e.g. the
            nearest region k* from ``SceneTokens.patch_region`` of one camera.
        valid: ``(h*w,)`` / ``(h, w)`` bool, False patches get ``invalid_colour``; None = all valid.
        grid_hw: ``(h, w)`` patches per column / row.
        stride: pixels per patch side.
        id_offset: added to every id before colouring (selects another colour stretch).

    Returns:
        ``(h*stride, w*stride, 3)`` float RGB in [0, 1]; pixel (v, u) has the colour of patch
        ``(v // stride, u // stride)``.
    """
    h, w = grid_hw
    ids = np.asarray(patch_region)
    if ids.size != h * w:
        raise ValueError(f"patch_region has {ids.size} entries, expected h*w = {h}*{w} = {h * w}")
    ids = ids.reshape(h, w)
    colours = id_colours(ids + id_offset)
    if valid is not None:
        mask = np.asarray(valid, dtype=bool)
        if mask.size != h * w:
            raise ValueError(f"valid has {mask.size} entries, expected h*w = {h * w}")
        colours = np.where(mask.reshape(h, w, 1), colours, np.asarray(invalid_colour))
    return np.repeat(np.repeat(colours, stride, axis=0), stride, axis=1)


def patch_grid_colour_image(
    grid_hw: tuple[int, int], stride: int = 8, valid: np.ndarray | None = None
) -> np.ndarray:
    """The Ex0 partition: every ``stride``×``stride`` window its own colour, ``(h*s, w*s, 3)``.

    Window ``i*w + j`` is numbered like the patch tokens; colours come from a stretch of
    :func:`id_colours` away from the region colours.
    """
    h, w = grid_hw
    return patch_colour_image(np.arange(h * w), valid, grid_hw, stride, id_offset=_GRID_ID_OFFSET)


def point_regions(groups: np.ndarray, n_points: int) -> np.ndarray:
    """The region each point is drawn in: ``groups (K, M)`` -> ``(N,)`` int, -1 = in no group.

    kNN groups overlap; a point shown in several groups is given to the group in which it is
    nearest to the center (its rank in the nearest-first member list; ties: the lower region
    id). A center is rank 0 of its own group, so it always carries its own region's colour.
    """
    groups = np.asarray(groups, dtype=np.int64)
    if groups.ndim != 2:
        raise ValueError(f"groups must be (K, M) member indices, got shape {groups.shape}")
    if groups.size and (groups.min() < 0 or groups.max() >= n_points):
        raise ValueError(f"groups index points outside 0..{n_points - 1}: [{groups.min()}, {groups.max()}]")
    k, m = groups.shape
    rank = np.broadcast_to(np.arange(m), (k, m))
    region = np.broadcast_to(np.arange(k)[:, None], (k, m))
    # One sortable score per (point, group) membership: lower rank wins, then lower id.
    score = (rank * k + region).ravel()
    best = np.full(n_points, np.iinfo(np.int64).max)
    np.minimum.at(best, groups.ravel(), score)
    return np.where(best == np.iinfo(np.int64).max, -1, best % max(k, 1))


def point_colours(groups: np.ndarray, n_points: int) -> np.ndarray:
    """``(N, 3)`` RGB of each point: its region's :func:`id_colours`, grey when in no group."""
    region = point_regions(groups, n_points)
    colours = id_colours(np.maximum(region, 0))
    return np.where(region[:, None] >= 0, colours, np.asarray(INVALID_COLOUR))
