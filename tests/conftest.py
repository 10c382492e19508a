"""Shared fixtures: a tiny policy configuration and hand-built batches in the canonical layout."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import pytest
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # no model hub here: fail fast, never hang
if not os.environ.get("DISPLAY"):
    # MuJoCo reads MUJOCO_GL once, at its first import (a test's importorskip("metaworld") can be
    # that import), so choose the headless backend before any test runs.
    os.environ.setdefault("MUJOCO_GL", "egl")
torch.set_num_threads(min(2, torch.get_num_threads()))

from patchalign.configuration import PolicyConfig  # noqa: E402

# A box inside the default (GNFactor) workspace where the hand-built scenes live.
SCENE_LOWER = (0.0, -0.4, 0.75)
SCENE_UPPER = (0.6, 0.4, 1.2)


def tiny_config(**overrides) -> PolicyConfig:
    """A policy small enough for unit tests (64² images, 8×8 patches, 256 points)."""
    base = dict(
        backbone_weights="random", image_size=64, embedding_dim=48, num_heads=4, num_points=256,
        region_stride=4, region_size=16, region_dim=32, num_language_layers=1, num_history_layers=1,
        num_cross_layers=1, num_self_layers=1, num_head_layers=1, num_train_timesteps=10,
        max_instruction_tokens=16, ffn_multiplier=2, position_schedule="squaredcos_cap_v2",
    )
    base.update(overrides)
    return PolicyConfig(**base)


def make_pcd(batch: int, ncam: int, size: int, generator: torch.Generator, holes: float = 0.1) -> torch.Tensor:
    """A table with a box on it, as an XYZ image ``(B, ncam, 3, size, size)``, with NaN holes."""
    lo, hi = torch.tensor(SCENE_LOWER), torch.tensor(SCENE_UPPER)
    v, u = torch.meshgrid(torch.linspace(0, 1, size), torch.linspace(0, 1, size), indexing="ij")
    pcd = torch.empty(batch, ncam, 3, size, size)
    for b in range(batch):
        for c in range(ncam):
            cx, cy = torch.rand(2, generator=generator) * 0.6 + 0.2
            box = ((u - cx).abs() < 0.15) & ((v - cy).abs() < 0.15)
            pcd[b, c, 0] = lo[0] + u * (hi[0] - lo[0])
            pcd[b, c, 1] = lo[1] + v * (hi[1] - lo[1])
            pcd[b, c, 2] = lo[2] + 0.05 + 0.15 * box.float()
    mask = torch.rand(batch, ncam, 1, size, size, generator=generator) < holes
    return pcd.masked_fill(mask, float("nan"))


def make_batch(config: PolicyConfig, batch: int = 2, seed: int = 0, *, with_action: bool = True) -> dict:
    """A random but well-formed batch for ``config`` (canonical layout, docs/contracts.md)."""
    g = torch.Generator().manual_seed(seed)
    size, ncam = config.image_size, config.num_cameras
    rgb = torch.rand(batch, ncam, 3, size, size, generator=g)
    pcd = make_pcd(batch, ncam, size, g)
    lo, hi = torch.tensor(SCENE_LOWER), torch.tensor(SCENE_UPPER)

    def poses(n: int) -> torch.Tensor:
        xyz = lo + torch.rand(batch, n, 3, generator=g) * (hi - lo)
        quat = torch.nn.functional.normalize(torch.randn(batch, n, 4, generator=g), dim=-1)
        openness = (torch.rand(batch, n, 1, generator=g) > 0.5).float()
        return torch.cat([xyz, quat, openness], dim=-1)

    out = {
        "rgb": rgb, "pcd": pcd, "gripper_history": poses(config.num_history),
        "instruction": [f"pick up the {c} block" for c in ("red", "blue", "green", "yellow")][:batch]
        + ["open the drawer"] * max(0, batch - 4),
    }
    if with_action:
        out["action"] = poses(config.horizon)
    return out


@pytest.fixture(scope="module")
def one_torch_thread():
    """One torch thread for a module (tiny training steps: 2 threads were 2-5x slower on a
    loaded 2-core machine), restored afterwards."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture
def config() -> PolicyConfig:
    return tiny_config()


def load_benchmark_script(name: str):
    """A script of ``benchmarks/`` (not a package) loaded as a module, for testing its parts."""
    path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
