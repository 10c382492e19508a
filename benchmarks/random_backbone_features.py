"""What a *random* CLIP RN50 provides: statistics of its stride-8/16/32 features.

open_clip zero-initialises the last BatchNorm scale of every residual branch, so each block of
a random RN50 is its shortcut path only. This script measures, for both random inits
(``open_clip`` and our ``nondegenerate``), on synthetic box scenes:

- effective rank of the channel covariance of the layer-2 (stride-8) features
  (exp of the entropy of the normalised eigenvalues);
- the share of variance in the top 5 principal components;
- how well the features separate pixels of different colours: the ratio of between-colour to
  total variance of layer-2 features over the 8×8 patches of the box scenes (1 = perfectly
  colour-coded, 0 = colour-blind).

Usage: python benchmarks/random_backbone_features.py [--out benchmarks/results/random-clip-backbone/random_backbone.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from patchalign.data.synthetic import make_synthetic_episode
from patchalign.encoders.clip_weights import load_clip
from patchalign.encoders.vision import FrozenCLIPResNet


def effective_rank(features: torch.Tensor) -> tuple[float, float]:
    x = features - features.mean(0, keepdim=True)
    eig = torch.linalg.eigvalsh(x.T @ x / len(x)).clamp(min=0).flip(0)
    p = eig / eig.sum()
    rank = float(torch.exp(-(p[p > 0] * p[p > 0].log()).sum()))
    return rank, float(p[:5].sum())


def colour_separation(features: torch.Tensor, labels: np.ndarray) -> float:
    x = features - features.mean(0, keepdim=True)
    total = float((x ** 2).sum())
    between = 0.0
    for lab in np.unique(labels):
        sel = torch.from_numpy(labels == lab)
        between += float(sel.sum()) * float((x[sel].mean(0) ** 2).sum())
    return between / total


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", default="benchmarks/results/random_backbone.json")
    parser.add_argument("--images", type=int, default=8)
    args = parser.parse_args()
    torch.set_num_threads(2)
    rng = np.random.default_rng(0)
    frames = [make_synthetic_episode(rng, image_size=128, num_frames=3).rgb[0, 0] for _ in range(args.images)]
    rgb = torch.from_numpy(np.stack(frames)).float() / 255.0  # (N, 3, 128, 128)
    # patch colour label: the dominant quantised colour of each 8x8 window
    q = (rgb * 3).round().long()
    code = (q[:, 0] * 16 + q[:, 1] * 4 + q[:, 2]).unfold(1, 8, 8).unfold(2, 8, 8).reshape(args.images, 16, 16, 64)
    labels = torch.mode(code, dim=-1).values.flatten().numpy()
    results = {}
    for init in ("open_clip", "nondegenerate"):
        clip = load_clip("random", random_init=init)
        backbone = FrozenCLIPResNet(clip.visual, ["layer2", "layer3", "layer4"])
        feats = backbone(rgb)
        row = {}
        for level, f in feats.items():
            flat = f.permute(0, 2, 3, 1).reshape(-1, f.shape[1])
            rank, top5 = effective_rank(flat)
            row[level] = {"effective_rank": round(rank, 1), "top5_variance": round(top5, 3), "channels": f.shape[1]}
        layer2 = feats["layer2"].permute(0, 2, 3, 1).reshape(-1, feats["layer2"].shape[1])
        row["layer2"]["colour_separation"] = round(colour_separation(layer2, labels), 3)
        results[init] = row
    print(json.dumps(results, indent=2))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
