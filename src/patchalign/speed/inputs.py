"""Benchmark configurations, synthetic inputs and the training step that the speed
measurements time."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from patchalign.errors import InvalidInputError, read_json_input
from patchalign.precision import PRECISIONS
from patchalign.precision import autocast as precision_autocast


if TYPE_CHECKING:  # heavy imports stay inside functions (``patchalign --help`` must be fast)
    import torch

    from patchalign.configuration import PolicyConfig
    from patchalign.policy.modeling import PatchAlignPolicy
    from patchalign.train.config import TrainConfig


NAMED_CONFIGS = ("rlbench", "metaworld", "smoke")


# --------------------------------------------------------------------------- configurations
def bench_config(name: str) -> "PolicyConfig":
    """The policy configuration a benchmark runs at (always with random CLIP weights).

    ``rlbench``: ``PolicyConfig()`` defaults (the paper's single-view RLBench setup);
    ``metaworld`` / ``smoke``: the model section of that training preset; a path: a JSON file
    holding a PolicyConfig dict or a TrainConfig (its ``model`` section is used).
    """
    from patchalign.configuration import PolicyConfig

    if name == "rlbench":
        return PolicyConfig(backbone_weights="random")
    if name in ("metaworld", "smoke"):
        from patchalign.train.config import load_preset

        preset = "metaworld_cpu" if name == "metaworld" else "smoke"
        return load_preset(preset).model.replace(backbone_weights="random")
    path = Path(name)
    if not path.is_file():
        raise InvalidInputError(f"--config must be one of {NAMED_CONFIGS} or a JSON file; {name!r} is neither")
    data = read_json_input(path, "the --config file")
    if not isinstance(data, dict):
        raise InvalidInputError(f"the --config file {path} holds no PolicyConfig or TrainConfig object")
    if "model" in data and isinstance(data["model"], dict):
        data = data["model"]
    return PolicyConfig.from_dict({**data, "backbone_weights": "random"})


# --------------------------------------------------------------------------- synthetic inputs
def synthetic_batch(config: "PolicyConfig", batch: int, *, seed: int = 0, with_action: bool = True,
                    holes: float = 0.05) -> dict[str, Any]:
    """A well-formed batch for ``config`` (docs/contracts.md layout) on a synthetic table scene.

    The XYZ image is a table plane inside the workspace box with two raised boxes per image and
    ``holes`` of the pixels set to NaN (missing depth), so point sampling, FPS and the
    patch-to-region assignment see a realistic, non-uniform cloud. Poses lie inside the box.

    Returns:
        ``rgb (B, ncam, 3, H, W)`` in [0, 1], ``pcd (B, ncam, 3, H, W)`` metres,
        ``instruction`` B strings, ``gripper_history (B, nhist, 8)``, and ``action (B, L, 8)``
        if ``with_action`` (xyz, unit quaternion xyzw, openness).
    """
    import torch

    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    g = torch.Generator().manual_seed(seed)
    size, ncam = config.image_size, config.num_cameras
    lo, hi = torch.tensor(config.workspace_lower), torch.tensor(config.workspace_upper)
    inner_lo, inner_hi = lo + 0.15 * (hi - lo), hi - 0.15 * (hi - lo)  # stay clear of the box walls
    v, u = torch.meshgrid(torch.linspace(0, 1, size), torch.linspace(0, 1, size), indexing="ij")
    pcd = torch.empty(batch, ncam, 3, size, size)
    table = inner_lo[2] + 0.1 * (inner_hi[2] - inner_lo[2])
    for b in range(batch):
        for c in range(ncam):
            height = torch.zeros(size, size)
            for _ in range(2):
                cx, cy = (torch.rand(2, generator=g) * 0.6 + 0.2).tolist()
                box = ((u - cx).abs() < 0.1) & ((v - cy).abs() < 0.1)
                height = torch.where(box, torch.full_like(height, 0.3 * float(inner_hi[2] - table)), height)
            pcd[b, c, 0] = inner_lo[0] + u * (inner_hi[0] - inner_lo[0])
            pcd[b, c, 1] = inner_lo[1] + v * (inner_hi[1] - inner_lo[1])
            pcd[b, c, 2] = table + height
    pcd = pcd.masked_fill(torch.rand(batch, ncam, 1, size, size, generator=g) < holes, float("nan"))

    def poses(n: int) -> torch.Tensor:
        xyz = inner_lo + torch.rand(batch, n, 3, generator=g) * (inner_hi - inner_lo)
        quat = torch.nn.functional.normalize(torch.randn(batch, n, 4, generator=g), dim=-1)
        openness = (torch.rand(batch, n, 1, generator=g) > 0.5).float()
        return torch.cat([xyz, quat, openness], dim=-1)

    colours = ("red", "blue", "green", "yellow", "purple", "orange", "cyan", "white")
    out: dict[str, Any] = {
        "rgb": torch.rand(batch, ncam, 3, size, size, generator=g),
        "pcd": pcd,
        "instruction": [f"put the {colours[i % len(colours)]} block in the drawer" for i in range(batch)],
        "gripper_history": poses(config.num_history),
    }
    if with_action:
        out["action"] = poses(config.horizon)
    return out


def store_batch(config: "TrainConfig", store: str, batch: int) -> dict[str, Any]:
    """``batch`` real training samples of ``store``, spread evenly over it (collated)."""
    from patchalign.data import EpisodeDataset, EpisodeStore, collate_samples
    from patchalign.train.feature_cache import sampler_config_for

    dataset = EpisodeDataset(EpisodeStore.open(store), sampler_config_for(config))
    stride = max(1, len(dataset) // batch)
    return collate_samples([dataset[i * stride] for i in range(batch)])


def with_backbone_features(policy: "PatchAlignPolicy", batch: dict[str, Any]) -> dict[str, Any]:
    """A copy of ``batch`` holding ``backbone_features {level: (B, ncam, C_l, h_l, w_l)}``:
    the frozen CLIP outputs a feature cache would supply (computed here once)."""
    import torch

    rgb = batch["rgb"]
    with torch.no_grad():
        features = policy.vision.backbone_features(rgb.flatten(0, 1))
    return {**batch, "backbone_features": {k: v.unflatten(0, rgb.shape[:2]) for k, v in features.items()}}


def autocast(precision: str):
    """bf16 autocast on the CPU, or nothing for fp32: the benchmarks time both as asked,
    native bf16 or not (``patchalign.precision`` says which the machine has)."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    return precision_autocast(precision, "cpu")


def train_step(policy: "PatchAlignPolicy", optimizer: "torch.optim.Optimizer", batch: dict[str, Any],
               precision: str) -> float:
    """One optimiser step (forward, backward, Adam); returns the loss."""
    optimizer.zero_grad(set_to_none=True)
    with autocast(precision):
        loss = policy.compute_loss(batch)
    loss.backward()
    optimizer.step()
    return float(loss.detach())


def make_optimizer(policy: "PatchAlignPolicy") -> "torch.optim.Optimizer":
    import torch

    # Adam lr 1e-4 as in the paper; the cost of a step does not depend on the values.
    return torch.optim.Adam(policy.trainable_parameters(), lr=1e-4)


