"""The PNG figures (a)-(e) of ``patchalign viz``."""

from __future__ import annotations

import logging
import math
import os
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from patchalign.apps.viz.capture import SceneCapture, capture_scene
from patchalign.apps.viz.colours import (
    INVALID_COLOUR,
    id_colours,
    patch_colour_image,
    patch_grid_colour_image,
    point_colours,
)
from patchalign.apps.viz.inputs import FrameBatch

if TYPE_CHECKING:  # heavy imports stay inside the functions that need them
    from patchalign.policy import PatchAlignPolicy

log = logging.getLogger(__name__)

_OVERLAY_ALPHA = 0.55
_DPI = 130


# ---------------------------------------------------------------------------- figures
@dataclass
class VizResult:
    """What :func:`render_figures` drew, for tests and callers.

    Attributes:
        files: figure name -> written PNG path.
        capture: the forward's :class:`SceneCapture` (``capture.scene`` is the fusion's output).
        grid_hw: (h, w) patches of one camera; camera: index of the drawn camera.
        patch_colours: ``(H, W, 3)`` the colouring of figure (c), or None (no patch assignment).
        grid_colours: ``(H, W, 3)`` the colouring of figure (d).
        point_colours: ``(N', 3)`` the colours of figure (b), or None (no regions).
        skipped: figure name -> why it was not drawn.
    """

    files: dict[str, Path]
    capture: SceneCapture
    grid_hw: tuple[int, int]
    camera: int
    patch_colours: np.ndarray | None
    grid_colours: np.ndarray
    point_colours: np.ndarray | None
    skipped: dict[str, str] = field(default_factory=dict)


def _new_figure(width: float, height: float):
    # The Agg canvas directly: no pyplot global state, works headless.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: Path) -> Path:
    """Write a figure as PNG atomically (temp file beside it, then rename)."""
    temp = path.with_name(f".tmp-{path.name}-{uuid.uuid4().hex[:8]}")
    try:
        # "tight" keeps multi-line titles and axis labels inside the canvas.
        fig.savefig(temp, format="png", dpi=_DPI, bbox_inches="tight", pad_inches=0.08)
        os.replace(temp, path)
    except BaseException:
        temp.unlink(missing_ok=True)
        raise
    return path


def _image_axes(ax, rgb: np.ndarray, title: str) -> None:
    ax.imshow(rgb, interpolation="nearest")
    ax.set_xlabel("u (pixels)")
    ax.set_ylabel("v (pixels)")
    ax.set_title(title, fontsize=10, pad=8)


def _patch_lines(ax, grid_hw: tuple[int, int], stride: int) -> None:
    h, w = grid_hw
    ax.vlines(np.arange(1, w) * stride - 0.5, -0.5, h * stride - 0.5, colors="white", linewidths=0.3, alpha=0.6)
    ax.hlines(np.arange(1, h) * stride - 0.5, -0.5, w * stride - 0.5, colors="white", linewidths=0.3, alpha=0.6)


def _hatch_invalid(ax, valid: np.ndarray, grid_hw: tuple[int, int], stride: int) -> None:
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Rectangle

    h, w = grid_hw
    rows, cols = np.nonzero(~valid.reshape(h, w))
    boxes = [Rectangle((c * stride - 0.5, r * stride - 0.5), stride, stride) for r, c in zip(rows, cols)]
    if boxes:
        ax.add_collection(PatchCollection(boxes, facecolor="none", edgecolor="0.25", hatch="////", linewidth=0))


def _invalid_legend(ax, extra: list | None = None) -> None:
    from matplotlib.patches import Patch

    handles = [Patch(facecolor=INVALID_COLOUR, edgecolor="0.25", hatch="////", label="no valid 3D point (masked)")]
    ax.legend(handles=handles + (extra or []), loc="upper right", fontsize=7, framealpha=0.85)


def draw_rgb(path: Path, rgb: np.ndarray, title: str) -> Path:
    """(a) the RGB frame ``(H, W, 3)`` in [0, 1]."""
    fig = _new_figure(4.8, 5.0)
    ax = fig.add_subplot()
    _image_axes(ax, rgb, "RGB input")
    fig.suptitle(title, fontsize=9)
    return _save(fig, path)


def draw_regions_3d(
    path: Path, points_m: np.ndarray, colours: np.ndarray, centers_m: np.ndarray, groups: np.ndarray,
    gripper_m: np.ndarray | None, title: str, *, examples: int = 8,
) -> Path:
    """(b) the regions of a cloud, in metres: 3D view, top-down view, and a few whole groups.

    Args:
        points_m: ``(N', 3)`` the downsampled cloud; colours ``(N', 3)`` from :func:`point_colours`.
        centers_m: ``(K, 3)`` the FPS centers; groups ``(K, M)`` their kNN members.
        gripper_m: ``(3,)`` the current gripper position, or None.
        examples: how many whole groups the third panel draws (the first FPS centers, which FPS
            spreads as far apart as it can).
    """
    from matplotlib.lines import Line2D

    from matplotlib.gridspec import GridSpec
    from matplotlib.ticker import MaxNLocator

    fig = _new_figure(16.5, 5.6)
    # A blank spacer column: constrained layout does not see the 3D axes' z label.
    grid = GridSpec(1, 4, figure=fig, width_ratios=[1.3, 0.06, 1, 1])
    ax3 = fig.add_subplot(grid[0, 0], projection="3d")
    ax2, axg = fig.add_subplot(grid[0, 2]), fig.add_subplot(grid[0, 3])
    grey = (colours == np.asarray(INVALID_COLOUR)).all(axis=1)
    k, m = groups.shape
    # Many centers would bury the points under their markers: smaller marks as K grows.
    mark = dict(c="black", marker="x", s=14 if k <= 300 else 4, linewidths=0.6 if k <= 300 else 0.35)
    ax3.scatter(*points_m.T, c=colours, s=3, depthshade=False, linewidths=0)
    ax3.scatter(*centers_m.T, depthshade=False, **mark)
    ax3.set_xlabel("x (m)")
    ax3.set_ylabel("y (m)")
    ax3.set_zlabel("z (m)")
    # Metric proportions, but no axis squashed below a quarter of the longest (flat tables).
    extent = np.ptp(points_m, axis=0)
    ax3.set_box_aspect(np.maximum(extent, 0.25 * extent.max()) if extent.max() > 0 else None)
    ax3.zaxis.set_major_locator(MaxNLocator(4))
    ax3.set_title("3D view, colour = region", fontsize=10)
    # Points in no group underneath, so they never hide a region.
    ax2.scatter(*points_m[grey, :2].T, c=[INVALID_COLOUR], s=4, linewidths=0)
    ax2.scatter(*points_m[~grey, :2].T, c=colours[~grey], s=4, linewidths=0)
    ax2.scatter(*centers_m[:, :2].T, **mark)
    ax2.set_title("top-down (xy): each point in the group whose center it is nearest", fontsize=9)
    shown = groups[: min(examples, k)]
    axg.scatter(*points_m[:, :2].T, c="0.85", s=4, linewidths=0)
    for region, members in enumerate(shown):
        axg.scatter(*points_m[members, :2].T, c=id_colours(region)[None], s=10, linewidths=0)
    axg.scatter(*centers_m[: len(shown), :2].T, c="black", marker="x", s=30, linewidths=1.0)
    axg.set_title(f"whole kNN groups (M={m}) of the first {len(shown)} FPS centers", fontsize=9)
    handles = [
        Line2D([], [], color="black", marker="x", linestyle="", label=f"region center c_k (K={k})"),
        Line2D([], [], color=INVALID_COLOUR, marker="o", linestyle="", label=f"point in no group ({int(grey.sum())})"),
    ]
    if gripper_m is not None:
        for ax, xyz in ((ax3, gripper_m), (ax2, gripper_m[:2]), (axg, gripper_m[:2])):
            ax.scatter(*xyz, c="red", s=60, marker="*", edgecolors="black", linewidths=0.5)
        handles.append(Line2D([], [], color="red", marker="*", linestyle="", markeredgecolor="black",
                              label="gripper (current)"))
    for ax in (ax2, axg):
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    fig.legend(handles=handles, loc="outside lower center", ncols=len(handles), fontsize=8)
    fig.suptitle(f"{title}\nPoint regions: N'={len(points_m)} points, K={k} FPS centers, "
                 f"M={m} nearest neighbours each; colour = region id (as in patch_regions.png)", fontsize=9)
    return _save(fig, path)


def draw_patch_colouring(
    path: Path, rgb: np.ndarray, colouring: np.ndarray, valid: np.ndarray, grid_hw: tuple[int, int],
    stride: int, *, heading: str, left_title: str, right_title: str, title: str,
) -> Path:
    """(c)/(d): a patch colouring ``(H, W, 3)`` over the RGB (left) and on its own (right)."""
    fig = _new_figure(9.6, 5.2)
    left, right = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    _image_axes(left, rgb, left_title)
    left.imshow(colouring, interpolation="nearest", alpha=_OVERLAY_ALPHA)
    _image_axes(right, colouring, right_title)
    for ax in (left, right):
        _patch_lines(ax, grid_hw, stride)
        _hatch_invalid(ax, valid, grid_hw, stride)
    _invalid_legend(right)
    fig.suptitle(f"{title}\n{heading}", fontsize=9)
    return _save(fig, path)


def draw_attention(
    path: Path, rgb: np.ndarray, weights: np.ndarray, valid: np.ndarray, grid_hw: tuple[int, int], stride: int,
    *, marks: dict[str, np.ndarray], note: str, title: str,
) -> Path:
    """(e) attention ``(heads, L, h*w)`` of the trajectory tokens over one camera's patch tokens.

    The large panel is the mean over heads and trajectory tokens, the small ones each head's
    mean over trajectory tokens; masked tokens (``valid (h*w,)`` False) are hatched, not drawn.
    ``marks``: label -> ``(n, 2)`` pixel positions (u, v) to draw (e.g. the predicted poses).
    """
    from matplotlib.gridspec import GridSpec

    heads = weights.shape[0]
    h, w = grid_hw
    extent = (-0.5, w * stride - 0.5, h * stride - 0.5, -0.5)
    hidden = ~valid.reshape(h, w)

    def as_map(values: np.ndarray) -> np.ndarray:
        return np.ma.masked_array(values.reshape(h, w), mask=hidden)

    cols = 2 if heads <= 4 else 4
    rows = math.ceil(heads / cols)
    fig = _new_figure(6.0 + 2.3 * cols, max(5.4, 2.4 * rows + 1.0))
    grid = GridSpec(rows, 1 + cols, figure=fig, width_ratios=[2.6] + [1] * cols)
    main = fig.add_subplot(grid[:, 0])
    _image_axes(main, rgb, "mean over heads and trajectory tokens")
    shown = main.imshow(as_map(weights.mean(axis=(0, 1))), extent=extent, cmap="inferno", alpha=0.65,
                        interpolation="nearest")
    fig.colorbar(shown, ax=main, shrink=0.8, label="attention weight")
    _hatch_invalid(main, valid, grid_hw, stride)
    drawn = [
        main.scatter(uv[:, 0], uv[:, 1], marker=marker, s=50, facecolors="none", edgecolors="cyan",
                     linewidths=1.4, label=label)
        for (label, uv), marker in zip(marks.items(), ("o", "s", "^", "D"))
    ]
    _invalid_legend(main, drawn)
    main.set_xlim(extent[0], extent[1])
    main.set_ylim(extent[2], extent[3])
    per_head = weights.mean(axis=1)
    for i in range(heads):
        ax = fig.add_subplot(grid[i // cols, 1 + i % cols])
        ax.imshow(rgb, interpolation="nearest")
        ax.imshow(as_map(per_head[i]), extent=extent, cmap="inferno", alpha=0.65, interpolation="nearest")
        ax.set_title(f"head {i} (own colour scale)", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(f"{title}\n{note}", fontsize=9)
    return _save(fig, path)


def _project(points: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray) -> np.ndarray:
    """World ``(n, 3)`` -> pixel ``(n, 2)`` (u, v); NaN behind the camera."""
    import torch

    from patchalign.geometry import project_to_pixels

    uv, _ = project_to_pixels(torch.as_tensor(points, dtype=torch.float64),
                              torch.as_tensor(intrinsics), torch.as_tensor(extrinsics))
    return uv.numpy()


def render_figures(
    policy: PatchAlignPolicy,
    frame: FrameBatch,
    out_dir: str | os.PathLike,
    *,
    attention: bool = False,
    description: str = "",
    seed: int = 0,
) -> VizResult:
    """Run the policy once on ``frame`` and write the figures (a)–(e) into ``out_dir``.

    Figures that the policy's fusion cannot give are skipped (logged and listed in
    ``VizResult.skipped``): (b) needs point regions (not ``baseline``/``patch_grid``), (c) a
    patch-to-region assignment (``patchalign`` only).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg = policy.config
    capture = capture_scene(policy, frame.batch, attention=attention, seed=seed)
    scene = capture.scene
    stride, side = cfg.patch_stride, cfg.patches_per_side
    grid_hw = (side, side)
    per_cam = side * side
    cam = frame.display
    patches = slice(cam * per_cam, (cam + 1) * per_cam)
    rgb = frame.batch["rgb"][0, cam].permute(1, 2, 0).numpy()
    patch_valid = scene.valid[0, patches].cpu().numpy()
    title = f"{frame.title}\n{description}" if description else frame.title
    files: dict[str, Path] = {}
    skipped: dict[str, str] = {}

    files["rgb"] = draw_rgb(out / "rgb.png", rgb, title)

    points_colour = None
    if scene.regions is not None:
        regions = scene.regions
        points_m = policy.denormalize_xyz(regions.points[0].float()).cpu().numpy()
        centers_m = policy.denormalize_xyz(regions.centers[0].float()).cpu().numpy()
        points_colour = point_colours(regions.groups[0].cpu().numpy(), len(points_m))
        gripper = frame.batch["gripper_history"][0, -1, :3].numpy()
        files["regions_3d"] = draw_regions_3d(out / "regions_3d.png", points_m, points_colour, centers_m,
                                              regions.groups[0].cpu().numpy(), gripper, title)
    else:
        skipped["regions_3d"] = f"fusion {cfg.fusion!r} builds no point regions"

    patch_colours = None
    if scene.patch_region is not None:
        assignment = scene.patch_region[0, patches].cpu().numpy()
        patch_colours = patch_colour_image(assignment, patch_valid, grid_hw, stride)
        used = len(np.unique(assignment[patch_valid]))
        files["patch_regions"] = draw_patch_colouring(
            out / "patch_regions.png", rgb, patch_colours, patch_valid, grid_hw, stride,
            heading=(f"PatchAlign: each {stride}×{stride} patch coloured by its nearest region "
                     f"k* = argmin_k ‖p_ij − c_k‖ ({used} of K={scene.regions.centers.shape[1]} regions "
                     f"used; colours as in regions_3d.png)"),
            left_title="nearest region over RGB", right_title="nearest region k* per patch", title=title,
        )
    else:
        skipped["patch_regions"] = f"fusion {cfg.fusion!r} assigns no regions to patches (only 'patchalign' does)"

    grid_colours = patch_grid_colour_image(grid_hw, stride, patch_valid)
    files["patch_grid"] = draw_patch_colouring(
        out / "patch_grid.png", rgb, grid_colours, patch_valid, grid_hw, stride,
        heading=(f"Ex0 patch grid: points grouped by fixed {stride}×{stride} pixel windows, "
                 f"one colour per window ({per_cam} windows)"),
        left_title="fixed windows over RGB", right_title="one group per window", title=title,
    )

    if capture.attention is not None:
        weights = capture.attention[0].cpu().numpy()  # (heads, L, S)
        on_camera = weights[..., patches]
        off_grid = weights[..., cam * per_cam:].sum(-1) - on_camera.sum(-1)
        marks = _attention_marks(frame, capture)
        note = (f"Attention of the {weights.shape[1]} trajectory token(s) over the scene tokens, first "
                f"cross-attention layer of the action expert, last of {capture.denoising_steps} denoising steps; "
                f"shown: this camera's patch tokens"
                + (f" (weight on other tokens: {float(off_grid.mean()):.2f})" if off_grid.mean() > 1e-3 else ""))
        files["attention"] = draw_attention(out / "attention.png", rgb, on_camera, patch_valid, grid_hw, stride,
                                            marks=marks, note=note, title=title)
    for name, why in skipped.items():
        log.info("viz: %s skipped: %s", name, why)
    return VizResult(files, capture, grid_hw, cam, patch_colours, grid_colours, points_colour, skipped)


def _attention_marks(frame: FrameBatch, capture: SceneCapture) -> dict[str, np.ndarray]:
    """Pixel positions of the current gripper and the predicted poses, when cameras are known."""
    if frame.intrinsics is None or frame.extrinsics is None or capture.prediction is None:
        return {}
    cam = frame.display
    intr, extr = frame.intrinsics[cam], frame.extrinsics[cam]
    height, width = frame.batch["rgb"].shape[-2:]
    marks = {
        "gripper (current)": _project(frame.batch["gripper_history"][0, -1:, :3].numpy(), intr, extr),
        "predicted position(s)": _project(capture.prediction[0, :, :3].float().cpu().numpy(), intr, extr),
    }
    inside = {
        label: uv[np.isfinite(uv).all(axis=1) & (uv[:, 0] >= -0.5) & (uv[:, 0] <= width - 0.5)
                  & (uv[:, 1] >= -0.5) & (uv[:, 1] <= height - 0.5)]
        for label, uv in marks.items()
    }
    for label, uv in inside.items():
        if len(uv) < len(marks[label]):
            log.info("viz: %d of the %s fall outside the image", len(marks[label]) - len(uv), label)
    return {label: uv for label, uv in inside.items() if len(uv)}
