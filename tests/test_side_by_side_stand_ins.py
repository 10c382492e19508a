"""The stand-ins of benchmarks/side_by_side_3dda.py compute what they replace."""

from __future__ import annotations

import sys

import torch

from conftest import load_benchmark_script


def _script():
    return load_benchmark_script("side_by_side_3dda")


def _brute_force_fps(pos: torch.Tensor, k: int, start: int) -> torch.Tensor:
    out = []
    for cloud in pos:
        chosen = [start]
        nearest = ((cloud - cloud[start]) ** 2).sum(-1)
        for _ in range(k - 1):
            chosen.append(int(nearest.argmax()))
            nearest = torch.minimum(nearest, ((cloud - cloud[chosen[-1]]) ** 2).sum(-1))
        out.append(chosen)
    return torch.tensor(out)


def test_the_fps_stand_in_is_farthest_point_sampling_in_any_dimension():
    fps = _script().farthest_point_sampler
    g = torch.Generator().manual_seed(0)
    for dim, start in ((3, 0), (120, 7)):
        pos = torch.randn(2, 300, dim, generator=g, dtype=torch.float64)
        assert torch.equal(fps(pos, 40, start), _brute_force_fps(pos, 40, start))


def test_the_clip_stand_in_builds_openais_rn50_layout():
    module = _script()
    saved = {k: sys.modules.get(k) for k in ("clip", "clip.model")}
    try:
        module.install_clip_stand_in()
        import clip

        model, transforms = clip.load("RN50")
        state = model.state_dict()
        assert state["text_projection"].shape == (512, 1024)
        assert {len({k.split(".")[2] for k in state if k.startswith(f"visual.layer{b}")}) for b in (1, 2, 3, 4)} == {3, 4, 6}
        visual = model.visual
        assert visual.relu1 is visual.act1 and transforms.transforms[-1].mean == module.CLIP_MEAN
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v
