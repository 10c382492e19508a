"""3D Diffuser Actor's public code and patchalign, timed side by side in one process.

3DDA (github.com/nickgkan/3d_diffuser_actor) is run at its GNFactor single-view configuration
(``scripts/train_keypose_gnfactor.sh``: C = 120, 3 history poses, 6D rotations, instructions on,
100 DDPM steps, FPS factor 5, one 256² front camera, trajectories of 2 poses), patchalign at its
``rlbench_single_view`` preset (the ``patchalign`` fusion and the ``baseline`` one, i.e. 3DDA's
architecture in our code). Both get random CLIP RN50 weights (no model hub here) and the same
synthetic table scene.

What stands in for what 3DDA imports and we cannot install here:

- ``clip`` (OpenAI's package, which downloads RN50): :func:`install_clip_stand_in` provides
  ``clip.load("RN50")`` with open_clip's ``ModifiedResNet`` at random weights (the same network,
  the layer names OpenAI's CLIP uses), so 3DDA's own ``load_clip`` builds its backbone from it;
- ``dgl`` (no wheel for this torch): where ``import dgl`` fails, ``dgl.geometry.farthest_point_sampler``
  is a pure-torch farthest point sampler with dgl's signature (any dimension, float64 in,
  a fixed start index). The JSON records which one ran.

Every row is a full training step (forward, loss, backward, Adam) or a batch-1 prediction with
the full DDPM chain; the codes alternate within each round (``patchalign.speed.timing``), the
order rotating, so load from other processes falls on all of them alike. Compare the rows of one
run as ratios. Set up and run::

    git clone https://github.com/nickgkan/3d_diffuser_actor /path/3dda   # or the library's fetch
    pip install einops
    python benchmarks/side_by_side_3dda.py --repo /path/3dda --threads 2 --repeats 10 \\
        --out benchmarks/results/speed-3dda-side-by-side/side_by_side_3dda.json
"""

from __future__ import annotations

import argparse
import sys
import types
from pathlib import Path

import torch

from patchalign.atomic import write_json_atomic
from patchalign.configuration import GNFACTOR_LOWER, GNFACTOR_UPPER
from patchalign.speed.inputs import autocast, make_optimizer, synthetic_batch, train_step
from patchalign.speed.timing import cpu_info, load_average, time_interleaved

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
TRAJECTORY_LENGTH = 2  # 3DDA's keypose runs interpolate current -> next keypose into 2 poses
INSTRUCTION_TOKENS = 53  # 3DDA's CLIP text features: (B, 53, 512)


# ------------------------------------------------------------------ stand-ins
def install_clip_stand_in(seed: int = 0) -> None:
    """A ``clip`` module whose ``load("RN50")`` returns a randomly initialised RN50."""
    import torchvision.transforms as T
    from open_clip.modified_resnet import ModifiedResNet as OpenClipResNet

    class ModifiedResNet(OpenClipResNet):
        """open_clip's RN50 under OpenAI's constructor and stem names (relu1..3)."""

        def __init__(self, layers, output_dim, heads, input_resolution=224, width=64):
            super().__init__(list(layers), output_dim, heads, image_size=input_resolution, width=width)
            self.relu1, self.relu2, self.relu3 = self.act1, self.act2, self.act3

    class CLIPStandIn(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.visual = ModifiedResNet((3, 4, 6, 3), 1024, 32)
            self.text_projection = torch.nn.Parameter(torch.empty(512, 1024))

    def load(name: str, *args, **kwargs):
        if name != "RN50":
            raise ValueError(f"the stand-in provides RN50 only, not {name!r}")
        torch.manual_seed(seed)
        model = CLIPStandIn()
        return model, T.Compose([T.Normalize(CLIP_MEAN, CLIP_STD)])

    clip = types.ModuleType("clip")
    clip.load = load
    clip_model = types.ModuleType("clip.model")
    clip_model.ModifiedResNet = ModifiedResNet
    clip.model = clip_model
    sys.modules["clip"], sys.modules["clip.model"] = clip, clip_model


def farthest_point_sampler(pos: torch.Tensor, npoints: int, start_idx: int = 0) -> torch.Tensor:
    """dgl's ``farthest_point_sampler``: ``pos (B, N, C)`` -> ``(B, npoints)`` int64 indices,
    starting at ``start_idx``, each next point the farthest (squared L2) from those chosen.

    Distances come from ``|x|^2 - 2 x.c + |c|^2`` (one matrix-vector product per point chosen):
    3DDA samples in its 120-d feature space, where forming every difference would cost the
    stand-in far more than dgl's C++ loop and distort the comparison.
    """
    batch, n, _ = pos.shape
    chosen = torch.empty(batch, npoints, dtype=torch.long, device=pos.device)
    nearest = torch.full((batch, n), float("inf"), dtype=pos.dtype, device=pos.device)
    current = torch.full((batch,), start_idx, dtype=torch.long, device=pos.device)
    rows = torch.arange(batch, device=pos.device)
    norms = pos.pow(2).sum(-1)
    for i in range(npoints):
        chosen[:, i] = current
        centre = pos[rows, current]
        dist = norms - 2 * torch.bmm(pos, centre[:, :, None])[..., 0] + norms[rows, current][:, None]
        nearest = torch.minimum(nearest, dist)
        current = nearest.argmax(-1)
    return chosen


def install_fps_stand_in_if_needed() -> str:
    """Use dgl where it imports; otherwise register the pure-torch sampler. Returns which."""
    try:
        import dgl.geometry  # noqa: F401

        return "dgl"
    except Exception:  # noqa: BLE001 - any failure to import dgl (missing, ABI) means the stand-in
        dgl = types.ModuleType("dgl")
        geometry = types.ModuleType("dgl.geometry")
        geometry.farthest_point_sampler = farthest_point_sampler
        dgl.geometry = geometry
        sys.modules["dgl"], sys.modules["dgl.geometry"] = dgl, geometry
        return "pure-torch stand-in"


# ------------------------------------------------------------------ 3DDA
def build_3dda(repo: Path):
    sys.path.insert(0, str(repo))
    from diffuser_actor.trajectory_optimization.diffuser_actor import DiffuserActor

    bounds = [list(GNFACTOR_LOWER), list(GNFACTOR_UPPER)]
    return DiffuserActor(backbone="clip", image_size=(256, 256), embedding_dim=120, num_vis_ins_attn_layers=2,
                         use_instruction=True, fps_subsampling_factor=5, gripper_loc_bounds=bounds,
                         rotation_parametrization="6D", quaternion_format="xyzw", diffusion_timesteps=100,
                         nhist=3, relative=False, lang_enhanced=False)


def inputs_3dda(ours: dict, batch: int, seed: int) -> dict:
    """3DDA's arguments from our synthetic batch: the same images, points and gripper poses."""
    g = torch.Generator().manual_seed(seed)
    history = ours["gripper_history"]
    target = ours["action"]
    trajectory = torch.cat([history[:, -1:], target[:, -1:]], dim=1)[:, :TRAJECTORY_LENGTH]
    return {
        "gt_trajectory": trajectory, "trajectory_mask": torch.zeros(batch, TRAJECTORY_LENGTH, dtype=torch.bool),
        "rgb_obs": ours["rgb"], "pcd_obs": torch.nan_to_num(ours["pcd"]),
        "instruction": torch.randn(batch, INSTRUCTION_TOKENS, 512, generator=g), "curr_gripper": history,
    }


def train_step_3dda(model, optimizer, inputs: dict, precision: str) -> float:
    optimizer.zero_grad(set_to_none=True)
    with autocast(precision):
        loss = model(**inputs)
    loss.backward()
    optimizer.step()
    return float(loss.detach())


# ------------------------------------------------------------------ main
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repo", type=Path, required=True, help="a checkout of nickgkan/3d_diffuser_actor")
    parser.add_argument("--batches", default="8,16")
    parser.add_argument("--precisions", default="fp32,bf16")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--predict-repeats", type=int, default=3, help="0 skips the DDPM-100 predictions")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    if not (args.repo / "diffuser_actor").is_dir():
        raise SystemExit(f"{args.repo} is not a checkout of 3d_diffuser_actor (no diffuser_actor/ in it)")
    torch.set_num_threads(args.threads)
    install_clip_stand_in()
    fps = install_fps_stand_in_if_needed()

    from patchalign.policy.modeling import PatchAlignPolicy
    from patchalign.train.config import load_preset

    preset = load_preset("rlbench_single_view").model.replace(backbone_weights="random")
    models = {"3dda": build_3dda(args.repo),
              "patchalign": PatchAlignPolicy(preset.replace(fusion="patchalign")),
              "baseline": PatchAlignPolicy(preset.replace(fusion="baseline"))}
    optimizers = {name: (torch.optim.Adam(m.parameters(), lr=1e-4) if name == "3dda" else make_optimizer(m))
                  for name, m in models.items()}
    rows = []
    for batch in [int(b) for b in args.batches.split(",")]:
        ours = synthetic_batch(preset, batch, seed=batch)
        theirs = inputs_3dda(ours, batch, seed=batch)
        for precision in args.precisions.split(","):
            fns = {"3dda": lambda p=precision: train_step_3dda(models["3dda"], optimizers["3dda"], theirs, p)}
            for name in ("patchalign", "baseline"):
                fns[name] = lambda n=name, p=precision: train_step(models[n], optimizers[n], ours, p)
            stats = time_interleaved(fns, args.repeats, args.warmup)
            rows.append({"step": f"train, batch {batch}, {precision}", "load": load_average(),
                         **{n: s["median"] for n, s in stats.items()}})
            print(rows[-1], flush=True)
    if args.predict_repeats:
        one = synthetic_batch(preset, 1, seed=1, with_action=False)
        their_one = inputs_3dda(synthetic_batch(preset, 1, seed=1), 1, seed=1)
        for precision in args.precisions.split(","):
            with torch.no_grad(), autocast(precision):
                fns = {"3dda": lambda: models["3dda"](**{**their_one, "gt_trajectory": None}, run_inference=True)}
                for name in ("patchalign", "baseline"):
                    fns[name] = lambda n=name: models[n].eval().predict_action(one, sampler="ddpm")
                stats = time_interleaved(fns, args.predict_repeats, 1)
            rows.append({"step": f"predict, batch 1, DDPM-100, {precision}", "load": load_average(),
                         **{n: s["median"] for n, s in stats.items()}})
            print(rows[-1], flush=True)
        # Our default sampler (DDIM, few steps, bf16); 3DDA's code has only its DDPM chain.
        with torch.no_grad(), autocast("bf16"):
            fns = {name: (lambda n=name: models[n].eval().predict_action(one, sampler="ddim", num_inference_steps=5))
                   for name in ("patchalign", "baseline")}
            stats = time_interleaved(fns, max(args.predict_repeats, 5), 1)
        rows.append({"step": "predict, batch 1, DDIM-5, bf16 (3DDA: its DDPM-100 bf16 row)", "load": load_average(),
                     "3dda": next((r["3dda"] for r in rows if r["step"] == "predict, batch 1, DDPM-100, bf16"), float("nan")),
                     **{n: s["median"] for n, s in stats.items()}})
        print(rows[-1], flush=True)
    print("\n| step | 3DDA's code | patchalign `baseline` | patchalign `patchalign` | 3DDA / PatchAlign |")
    print("|---|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['step']} | {r['3dda']:.2f} | {r['baseline']:.2f} | {r['patchalign']:.2f} | "
              f"{r['3dda'] / r['patchalign']:.2f}x |")
    if args.out:
        write_json_atomic(args.out, {**cpu_info(), "threads": args.threads,
                                     "repeats": args.repeats, "fps": fps, "rows": rows}, default=str)


if __name__ == "__main__":
    main()
