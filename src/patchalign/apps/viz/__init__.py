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
import os
from typing import TYPE_CHECKING


if TYPE_CHECKING:  # heavy imports stay inside the functions that need them
    import torch

    from patchalign.policy import PolicyConfig


from patchalign.apps.viz.figures import VizResult, render_figures
from patchalign.apps.viz.inputs import _check_index, frame_cameras, fresh_default_config, load_frame, load_policy
from patchalign.errors import InvalidInputError

log = logging.getLogger(__name__)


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
        raise InvalidInputError(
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
