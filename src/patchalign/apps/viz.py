"""``patchalign viz``: figures of what PatchAlign's fusion does on one observation (paper Fig. 3).

For one frame of an episode store, the policy's own scene encoder is run once and its output,
a :class:`~patchalign.fusion.SceneTokens`, is drawn as PNG figures:

(a) ``rgb.png`` — the RGB frame the policy sees;
(b) ``regions_3d.png`` — the downsampled point cloud coloured by region (FPS center + its kNN
    group, method.md §2b), as a 3D scatter and a top-down xy view, in metres;
(c) ``patch_regions.png`` — every 8×8 patch coloured by its nearest region k* (method.md §2c),
    i.e. which region feature PatchAlign concatenated to that patch's token;
(d) ``patch_grid.png`` — the fixed pixel-window partition of the Ex0 ablation (paper Table III),
    one colour per window, for comparison;
(e) ``attention.png`` (``--attention``) — the attention of the trajectory token(s) over the
    scene tokens in the first cross-attention layer of the action expert, at the last
    denoising step of a prediction.

The region colouring is never recomputed here: a forward hook on ``policy.fusion`` keeps the
one ``SceneTokens`` the fusion produced (its ``regions`` and ``patch_region``), and the
figures read it. The attention is recomputed from that layer's own q projection, AdaLN and
rotary code on the inputs a forward hook captured, so the policy code is untouched.

Colours are a fixed function of the id (:func:`id_colours`): a region id has the same colour in
(b) and (c), whatever K is (256–1024 in the paper's setups).
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # heavy imports stay inside the functions that need them
    import torch

    from patchalign.data import EpisodeStore
    from patchalign.fusion import SceneTokens
    from patchalign.policy import PatchAlignPolicy, PolicyConfig

log = logging.getLogger(__name__)

__all__ = [
    "INVALID_COLOUR",
    "FrameBatch",
    "PolicySource",
    "SceneCapture",
    "VizResult",
    "attention_weights",
    "capture_scene",
    "id_colours",
    "load_frame",
    "load_policy",
    "patch_colour_image",
    "patch_grid_colour_image",
    "point_colours",
    "point_regions",
    "register",
    "render_figures",
    "run_viz",
]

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
_OVERLAY_ALPHA = 0.55
_DPI = 130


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


# ------------------------------------------------------------------- attention weights
def attention_weights(
    block: Any,
    x: torch.Tensor,
    cond: torch.Tensor | None,
    context_kv: tuple[torch.Tensor, torch.Tensor],
    rotary_x: tuple[torch.Tensor, torch.Tensor] | None,
    key_valid: torch.Tensor | None,
) -> torch.Tensor:
    """Softmax weights of one cross-attention :class:`~patchalign.policy.attention.AttentionBlock`.

    Recomputes what the block's SDPA call uses, with the block's own modules: AdaLN of the
    queries, the q projection, the rotary code, and the already projected (rotated) keys.

    Args:
        block: the cross-attention block (e.g. ``policy.expert.cross_layers[0]``).
        x: ``(B, L, C)`` the queries entering the block (trajectory tokens).
        cond: ``(B, C)`` the AdaLN condition (or None for an unconditioned block).
        context_kv: the block's (k ``(B, heads, S, d_qk)``, v) of the scene.
        rotary_x: (cos, sin) of the queries' positions, or None.
        key_valid: ``(B, S)`` bool, False keys get weight 0.

    Returns:
        ``(B, heads, L, S)`` float32 weights; each query's row sums to 1 over valid keys.
    """
    import torch

    from patchalign.policy.attention import apply_rotary

    attn = block.attn
    if not getattr(attn, "cross", False):
        raise ValueError("attention_weights needs a cross-attention block")
    queries = block.norm_attn(x, cond)
    q = attn.q(queries).unflatten(-1, (attn.heads, attn.qk_dim)).transpose(1, 2)  # (B, h, L, d)
    if rotary_x is not None:
        q = apply_rotary(q, *rotary_x)
    k = context_kv[0]
    # SDPA's default scale is 1/sqrt(query width): the qk head width here.
    logits = (q.float() @ k.float().transpose(-1, -2)) / math.sqrt(q.shape[-1])
    if key_valid is not None:
        logits = logits.masked_fill(~key_valid[:, None, None, :], float("-inf"))
    return torch.softmax(logits, dim=-1)


# ------------------------------------------------------------------------------ inputs
@dataclass
class FrameBatch:
    """One frame of a store as a one-sample policy batch, plus what the figures label.

    Attributes:
        batch: canonical batch (docs/contracts.md), B = 1, at the policy's image size.
        cameras: names of the cameras in the batch, in order.
        display: index into ``cameras`` of the camera drawn.
        intrinsics: ``(ncam, 3, 3)`` scaled to the batch's image size, or None.
        extrinsics: ``(ncam, 4, 4)`` camera-to-world of this frame, or None.
        title: "task · episode · frame · camera" line for the figures.
    """

    batch: dict[str, Any]
    cameras: list[str]
    display: int
    intrinsics: np.ndarray | None
    extrinsics: np.ndarray | None
    title: str


def _check_index(value: int, count: int, what: str, where: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{what} must be an int, got {type(value).__name__}")
    if count == 0:
        raise IndexError(f"{where} has no {what}s")
    if not 0 <= value < count:
        raise IndexError(f"{what} {value} out of range: {where} has {count} {what}s (valid: 0..{count - 1})")


def frame_cameras(
    stored: Sequence[str], num_cameras: int, *, camera: str | None, trained: Sequence[str] | None
) -> tuple[list[str], int]:
    """Which cameras feed the policy and which one is drawn.

    A one-camera policy sees ``camera`` (default: its training camera, else the first stored);
    a multi-camera policy sees its training cameras (default: every stored camera) and
    ``camera`` only picks the one drawn.

    Returns:
        (camera names for the batch, index of the drawn one)
    """
    stored = list(stored)
    for name in [camera, *(trained or [])]:
        if name is not None and name not in stored:
            raise ValueError(f"camera {name!r} is not in this episode; available: {stored}")
    if num_cameras == 1:
        cams = [camera or (trained[0] if trained else stored[0])]
    else:
        cams = list(trained) if trained else stored
        if len(cams) != num_cameras:
            raise ValueError(f"the policy takes {num_cameras} cameras, the episode offers {cams}")
    if camera is not None and camera not in cams:
        raise ValueError(f"camera {camera!r} is not one of the policy's cameras {cams}")
    return cams, cams.index(camera) if camera is not None else 0


def load_frame(
    store: EpisodeStore,
    episode: int,
    frame: int,
    *,
    cameras: Sequence[str],
    image_size: int,
    num_history: int,
    display: int = 0,
) -> FrameBatch:
    """Read one frame as a policy batch (B = 1).

    Args:
        store: the episode store.
        episode, frame: which observation (checked: the error names the valid range).
        cameras: camera names, in the policy's order.
        image_size: the policy's square input size; images are resized to it (RGB bilinear,
            xyz nearest, as the training sampler does).
        num_history: gripper states in ``gripper_history``.
        display: index into ``cameras`` of the drawn camera.
    """
    from patchalign.data.sampler import history_window
    from patchalign.policy.closed_loop import Observation, observation_batch

    _check_index(episode, len(store), "episode", f"the store {store.path}")
    meta = store.episode_meta(episode)
    _check_index(frame, meta.num_frames, "frame", f"episode {episode} ({meta.name})")
    images = store.load_frames(episode, [frame], list(cameras))
    low = store.low_dim(episode)
    height, width = images["rgb"].shape[-2:]
    # The same conversion a closed-loop policy applies to a live observation.
    obs = Observation(pose=low["proprio"][frame], instruction=meta.instruction, task=meta.task,
                      rgb=images["rgb"][0], pcd=images["pcd"][0])
    batch = observation_batch(obs, history_window(low["proprio"], frame, num_history),
                              image_size=(image_size, image_size))
    cam_ids = [meta.cameras.index(c) for c in cameras]
    intrinsics = extrinsics = None
    if "intrinsics" in low and "extrinsics" in low:
        intrinsics = np.array(low["intrinsics"][cam_ids], dtype=np.float64)
        # Pixel-centre aligned resize: u' + 0.5 = (u + 0.5) * s.
        for row, scale in ((0, image_size / width), (1, image_size / height)):
            intrinsics[:, row, :2] *= scale
            intrinsics[:, row, 2] = (intrinsics[:, row, 2] + 0.5) * scale - 0.5
        extrinsics = np.array(low["extrinsics"][frame][cam_ids], dtype=np.float64)
    title = f"{meta.task} · episode {episode} · frame {frame}/{meta.num_frames - 1} · camera {cameras[display]!r}"
    return FrameBatch(batch, list(cameras), display, intrinsics, extrinsics, title)


# ------------------------------------------------------------------------------ policy
@dataclass
class PolicySource:
    """A policy for the figures and the words that say where it came from.

    Attributes:
        policy: in eval mode; None for the default config, built by :func:`run_viz` once the
            frame is known (its workspace and image size come from the frame).
        description: for figure titles (says "untrained" for a fresh policy).
        trained_cameras: the cameras the checkpoint/preset was trained on, if known.
    """

    policy: PatchAlignPolicy | None
    description: str
    trained_cameras: list[str] | None = None


def load_policy(
    *, checkpoint: str | os.PathLike | None = None, preset: str | None = None, backbone_weights: str | None = None
) -> PolicySource:
    """The policy to visualise: a checkpoint, or a fresh (untrained, random CLIP) one.

    Without a checkpoint the policy is built from the preset's model config (or the default
    config) with ``backbone_weights="random"``; the default config's workspace and image size
    are then taken from the frame (see :func:`fresh_default_config`), so ``policy`` is None
    until :func:`run_viz` builds it.
    """
    from patchalign.policy import PatchAlignPolicy

    if checkpoint is not None and preset is not None:
        raise ValueError("give --checkpoint or --preset, not both")
    if checkpoint is not None:
        from patchalign.train.checkpoint import policy_folder, read_checkpoint_config

        folder = policy_folder(checkpoint)
        overrides = {"backbone_weights": backbone_weights} if backbone_weights else {}
        policy = PatchAlignPolicy.from_pretrained(folder, **overrides).eval()
        meta = read_checkpoint_config(folder)
        cameras = (meta.get("train_config") or {}).get("data", {}).get("cameras")
        step = meta.get("step")
        what = f"checkpoint {folder.name}" + (f" (step {step})" if step is not None else "")
        return PolicySource(policy, f"{what}, fusion={policy.config.fusion}", cameras)
    if preset is not None:
        from patchalign.train.config import load_preset

        train = load_preset(preset)
        config = train.model.replace(backbone_weights="random", language_weights=None)
        policy = PatchAlignPolicy(config).eval()
        return PolicySource(
            policy, f"UNTRAINED policy (preset {preset!r}, random weights), fusion={config.fusion}",
            train.data.cameras,
        )
    return PolicySource(None, "UNTRAINED policy (default config, random weights, workspace fitted to this frame)")


def fresh_default_config(pcd: np.ndarray, gripper_xyz: np.ndarray, image_hw: tuple[int, int]) -> PolicyConfig:
    """The default PolicyConfig with random weights, sized and bounded for this frame.

    An untrained policy has no workspace of its own, and the default (RLBench) box would mark
    most other scenes invalid; the box is fitted around the frame's valid points and gripper
    (5% margin), and the image size is the frame's (rounded down to a multiple of 8).

    Args:
        pcd: ``(ncam, 3, H, W)`` world xyz (NaN invalid).
        gripper_xyz: ``(n, 3)`` gripper positions to include.
        image_hw: the frame's (H, W).
    """
    from patchalign.policy import PolicyConfig

    points = np.moveaxis(pcd, 1, -1).reshape(-1, 3)
    points = np.concatenate([points[np.isfinite(points).all(axis=1)], gripper_xyz.reshape(-1, 3)])
    lower, upper = points.min(axis=0), points.max(axis=0)
    margin = 0.05 * np.maximum(upper - lower, 0.1)
    side = min(image_hw) // 8 * 8
    if side < 8:
        raise ValueError(f"image of {image_hw} pixels is too small for 8×8 patches")
    return PolicyConfig(
        backbone_weights="random", image_size=side, num_cameras=1,
        workspace_lower=tuple((lower - margin).tolist()), workspace_upper=tuple((upper + margin).tolist()),
    )


# ------------------------------------------------------------------------ the forward
@dataclass
class SceneCapture:
    """What one forward of the policy gave the figures.

    Attributes:
        scene: the :class:`SceneTokens` the fusion module returned (the very object).
        attention: ``(B, heads, L, S)`` weights of the first cross-attention layer at the last
            denoising step, or None.
        prediction: ``(B, L, 8)`` predicted poses (world), or None.
        denoising_steps: how many denoising steps the prediction ran (the attention is of the last).
    """

    scene: SceneTokens
    attention: torch.Tensor | None = None
    prediction: torch.Tensor | None = None
    denoising_steps: int = 0


def capture_scene(policy: PatchAlignPolicy, batch: dict[str, Any], *, attention: bool = False,
                  seed: int = 0) -> SceneCapture:
    """Run the policy once and keep the fusion's output (and, if asked, the attention).

    Without ``attention`` the forward is ``policy.encode_scene``; with it, a full
    ``predict_action`` (seeded sampling noise) whose first cross-attention layer is hooked.
    Either way the scene tokens are the ones the fusion module returned in that forward.
    """
    import torch

    from patchalign.policy.batch import validate_batch

    validate_batch(batch, policy.config, training=False)
    scenes: list[Any] = []
    calls: list[dict[str, Any]] = []

    def keep_scene(module, args, output):
        scenes.append(output)

    def keep_inputs(module, args, kwargs, output):
        cond = args[1] if len(args) > 1 else kwargs.get("cond")
        calls.append({"x": args[0], "cond": cond, **kwargs})

    handles = [policy.fusion.register_forward_hook(keep_scene)]
    if attention:
        if not len(policy.expert.cross_layers):
            raise ValueError("this policy has no cross-attention layer (num_cross_layers=0): no attention to show")
        handles.append(policy.expert.cross_layers[0].register_forward_hook(keep_inputs, with_kwargs=True))
    try:
        with torch.no_grad():
            if attention:
                generator = torch.Generator(device=batch["rgb"].device).manual_seed(seed)
                prediction = policy.predict_action(batch, generator=generator)
            else:
                prediction = None
                policy.encode_scene(batch)
    finally:
        for handle in handles:
            handle.remove()
    if len(scenes) != 1:
        raise RuntimeError(f"expected one fusion forward, saw {len(scenes)}")
    scene = scenes[0]
    if not attention:
        return SceneCapture(scene)
    last = calls[-1]
    layer = policy.expert.cross_layers[0]
    kv = last.get("context_kv")
    with torch.no_grad():
        if kv is None:
            kv = layer.project_context(last["context"], last.get("rotary_context"))
        weights = attention_weights(layer, last["x"], last["cond"], kv, last.get("rotary_x"), last.get("key_valid"))
        weights = _on_full_grid(weights, scene.valid)
    return SceneCapture(scene, weights, prediction, len(calls))


def _on_full_grid(weights: "torch.Tensor", valid: "torch.Tensor") -> "torch.Tensor":
    """``(B, h, L, S')`` weights over the tokens the expert kept -> ``(B, h, L, S)`` over the fusion's.

    The expert drops tokens without geometry (:func:`patchalign.policy.expert.drop_invalid`);
    they had weight 0, and get it back at their grid positions.
    """
    from patchalign.policy.expert import valid_first_index

    index = valid_first_index(valid)
    if index is None or weights.shape[-1] == valid.shape[1]:
        return weights
    full = weights.new_zeros(*weights.shape[:-1], valid.shape[1])
    return full.scatter(-1, index[:, None, None, :].expand_as(weights), weights)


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


# ------------------------------------------------------------------------------- entry
def run_viz(
    store: str | os.PathLike,
    episode: int,
    frame: int,
    out_dir: str | os.PathLike,
    *,
    checkpoint: str | os.PathLike | None = None,
    preset: str | None = None,
    camera: str | None = None,
    attention: bool = False,
    backbone_weights: str | None = None,
) -> VizResult:
    """Everything ``patchalign viz`` does: open the store, get the policy, write the figures."""
    from patchalign.data import EpisodeStore

    episodes = EpisodeStore.open(store)
    # Check the indices before building a model: a typo should not cost a CLIP init.
    _check_index(episode, len(episodes), "episode", f"the store {episodes.path}")
    meta = episodes.episode_meta(episode)
    _check_index(frame, meta.num_frames, "frame", f"episode {episode} ({meta.name})")
    source = load_policy(checkpoint=checkpoint, preset=preset, backbone_weights=backbone_weights)
    policy = source.policy
    if policy is None:
        cams, _ = frame_cameras(meta.cameras, 1, camera=camera, trained=None)
        raw = episodes.load_frames(episode, [frame], cams)["pcd"][0]
        history = episodes.low_dim(episode)["proprio"][: frame + 1, :3]
        from patchalign.policy import PatchAlignPolicy

        policy = PatchAlignPolicy(fresh_default_config(raw, history, meta.image_size)).eval()
    cfg = policy.config
    cams, display = frame_cameras(meta.cameras, cfg.num_cameras, camera=camera, trained=source.trained_cameras)
    batch = load_frame(episodes, episode, frame, cameras=cams, image_size=cfg.image_size,
                       num_history=cfg.num_history, display=display)
    _check_in_workspace(batch.batch["pcd"], cfg)
    return render_figures(policy, batch, out_dir, attention=attention, description=source.description)


def _check_in_workspace(pcd: torch.Tensor, cfg: PolicyConfig) -> None:
    """Refuse a frame with no point inside the policy's workspace (nothing to draw), warn when few."""
    import torch

    lo, hi = torch.tensor(cfg.workspace_lower), torch.tensor(cfg.workspace_upper)
    xyz = pcd.permute(0, 1, 3, 4, 2)
    inside = (torch.isfinite(xyz).all(-1) & (xyz >= lo).all(-1) & (xyz <= hi).all(-1)).float().mean().item()
    if inside == 0.0:
        raise ValueError(
            f"no point of this frame lies inside the policy's workspace {cfg.workspace_lower}..{cfg.workspace_upper}; "
            "use a checkpoint/preset made for this store, or neither (a fresh policy fitted to the frame)"
        )
    if inside < 0.1:
        log.warning("viz: only %.1f%% of the pixels lie inside the policy's workspace", 100 * inside)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``patchalign viz`` to the top-level CLI."""
    parser = subparsers.add_parser(
        "viz",
        help="figures of the regions, patch assignment and attention on one frame",
        description=(
            "Write PNG figures of one observation: rgb.png, regions_3d.png (point regions), "
            "patch_regions.png (each patch's nearest region, PatchAlign), patch_grid.png (the Ex0 "
            "fixed windows) and, with --attention, attention.png."
        ),
    )
    parser.add_argument("--store", required=True, help="episode store folder")
    parser.add_argument("--episode", type=int, required=True, help="episode index in the store")
    parser.add_argument("--frame", type=int, required=True, help="frame index in the episode")
    parser.add_argument("--out", required=True, help="folder for the PNG files")
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--checkpoint", help="a saved policy / checkpoint folder, or a run folder (uses its last)")
    source.add_argument("--preset", help="build a fresh, untrained policy from this training preset")
    parser.add_argument("--camera", help="camera to draw (default: the policy's first)")
    parser.add_argument("--attention", action="store_true",
                        help="also run a prediction and draw the trajectory tokens' cross-attention")
    parser.add_argument("--backbone-weights", help="override the checkpoint's CLIP weights source (file moved)")
    parser.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    result = run_viz(
        args.store, args.episode, args.frame, args.out, checkpoint=args.checkpoint, preset=args.preset,
        camera=args.camera, attention=args.attention, backbone_weights=args.backbone_weights,
    )
    for name, path in result.files.items():
        log.info("viz: wrote %s (%s)", path, name)
    return 0

