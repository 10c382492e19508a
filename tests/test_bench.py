"""Smoke tests of the benchmark code path (``patchalign bench``) on a tiny policy.

No timing is asserted (the machine is shared); what is checked is that the benchmarks measure
what they claim: the cached-feature step computes the same loss as the full one, the module
timer leaves the policy untouched and accounts for the time it reports, the interleaved timer
runs every variant the stated number of times, the synthetic inputs are valid policy inputs,
and the JSON/table output holds every variant.
"""

from __future__ import annotations

import json
import math

import pytest
import torch

from conftest import tiny_config
from patchalign.apps import bench as bench_app
from patchalign.speed import inputs, measure, timing
from patchalign.policy.batch import validate_batch
from patchalign.policy.modeling import PatchAlignPolicy


@pytest.fixture(scope="module")
def policy() -> PatchAlignPolicy:
    torch.manual_seed(0)
    return PatchAlignPolicy(tiny_config(num_train_timesteps=10))


def test_synthetic_batch_is_valid_input(policy):
    cfg = policy.config
    data = inputs.synthetic_batch(cfg, 3, seed=1, holes=0.1)
    assert validate_batch(data, cfg, training=True) == 3
    pcd = data["pcd"]
    finite = torch.isfinite(pcd).all(dim=2)
    assert 0.05 < (~finite).float().mean() < 0.15  # the requested holes, no more
    lo, hi = torch.tensor(cfg.workspace_lower), torch.tensor(cfg.workspace_upper)
    pts = pcd.permute(0, 1, 3, 4, 2)[finite]
    assert ((pts >= lo) & (pts <= hi)).all()
    for key in ("gripper_history", "action"):
        poses = data[key]
        assert ((poses[..., :3] >= lo) & (poses[..., :3] <= hi)).all()
        assert torch.allclose(poses[..., 3:7].norm(dim=-1), torch.ones(poses.shape[:-1]), atol=1e-5)
    # Deterministic in the seed.
    again = inputs.synthetic_batch(cfg, 3, seed=1, holes=0.1)
    assert torch.equal(torch.nan_to_num(again["pcd"]), torch.nan_to_num(pcd))


def test_cached_features_give_the_same_loss(policy):
    """The 'cached' training rows must time the same computation minus the frozen backbone."""
    cfg = policy.config
    data = inputs.synthetic_batch(cfg, 2, seed=2)
    data["sample_seeds"] = torch.tensor([11, 12])
    cached = inputs.with_backbone_features(policy, data)
    assert set(cached["backbone_features"]) == set(policy.vision.levels)
    for level, feat in cached["backbone_features"].items():
        assert feat.shape[:2] == (2, cfg.num_cameras)
    policy.train()
    full = policy.compute_loss(data)
    fast = policy.compute_loss(cached)
    torch.testing.assert_close(fast, full, rtol=1e-5, atol=1e-6)


def test_time_interleaved_runs_each_variant_as_asked():
    calls: list[str] = []
    fns = {name: (lambda name=name: calls.append(name)) for name in ("a", "b", "c")}
    stats = timing.time_interleaved(fns, repeats=4, warmup=1, repeats_of={"c": 2})
    assert calls.count("a") == 5 and calls.count("b") == 5 and calls.count("c") == 3
    assert stats["a"]["n"] == 4 and stats["c"]["n"] == 2
    # The order rotates: the second timed round starts with 'b'.
    assert calls[3:6] == ["a", "b", "c"] and calls[6] == "b"
    with pytest.raises(ValueError):
        timing.time_interleaved(fns, repeats=0, warmup=0)


def test_module_timer_is_transparent_and_accounts_for_the_time(policy):
    cfg = policy.config
    policy.eval()
    one = inputs.synthetic_batch(cfg, 1, seed=3, with_action=False)
    gen = lambda: torch.Generator().manual_seed(5)  # noqa: E731
    plain = policy.predict_action(one, sampler="ddim", num_inference_steps=3, generator=gen())
    with measure.ModuleTimer(policy) as timer:
        timed = policy.predict_action(one, sampler="ddim", num_inference_steps=3, generator=gen())
    assert torch.equal(plain, timed)
    assert timer.calls["denoise"] == 3 and timer.calls["encode"] == 1 and timer.calls["backbone"] == 1
    # Nothing is left wrapped on the instances.
    assert "forward" not in vars(policy.vision.backbone) and "denoise" not in vars(policy.expert)
    parts = timer.exclusive()
    assert all(v >= -1e-3 for v in parts.values()), parts
    encode_parts = sum(v for k, v in parts.items() if k != "denoising")
    assert encode_parts <= timer.totals["encode"] + 1e-3


def test_run_benchmarks_covers_every_variant(policy, tmp_path):
    cfg = policy.config
    payload = measure.run_benchmarks(
        cfg, what=["train", "predict", "points", "profile"], repeats=1, warmup=0, train_batches=[2],
        steps=[5, 3, 50], predict_batch=2, recompute_repeats=1, point_batches=[1], profile_batch=2,
        profile_steps=3, threads=1, out_dir=tmp_path, config_name="tiny", policy=policy,
    )
    names = {t["name"] for t in payload["timings"]}
    for precision in ("fp32", "bf16"):
        assert {f"train b2 {precision}", f"train b2 {precision} cached"} <= names
        # 50 >= the 10-step chain: skipped; the full chain is DDPM.
        assert {f"predict b1 ddpm-10 {precision}", f"predict b1 ddim-5 {precision}",
                f"predict b1 ddim-3 {precision}", f"predict b1 dpmsolver-5 {precision}"} <= names
        assert f"predict b1 ddim-50 {precision}" not in names
    assert {"predict b1 ddpm-10 fp32 recompute", "predict b2 ddim-3 fp32", "encode b1 fp32"} <= names
    assert any(n.startswith("fps b1") for n in names) and any(n.startswith("knn b1") for n in names)
    checks = payload["point_checks"]
    radii = [v for k, v in checks.items() if k.startswith("b1_fps_") and k.endswith("_coverage_radius")]
    assert len(radii) >= 2 and max(radii) <= 2 * min(radii)  # every exact FPS is a 2-approximation
    assert checks["b1_knn_max_distance_gap"] < 1e-5
    assert all(t["median_s"] > 0 and math.isfinite(t["median_s"]) for t in payload["timings"])
    kinds = [(p["kind"], p.get("sampler")) for p in payload["profile"]]
    assert kinds == [("train", None), ("predict", "ddpm"), ("predict", "ddim")]
    train_profile = payload["profile"][0]
    total = sum(m["seconds"] for m in train_profile["modules"])
    assert 0.5 * train_profile["total_s"] < total < 1.2 * train_profile["total_s"]
    assert (tmp_path / "profile_tiny_train_b2_fp32.txt").is_file()
    out = tmp_path / "speed.json"
    measure.write_json_atomic(out, payload)
    assert json.loads(out.read_text())["meta"]["config_name"] == "tiny"
    table = measure.format_table(payload)
    assert "predict b1 ddpm-10 fp32 recompute" in table and "profile train b2 fp32" in table


def test_memory_child_reports_peaks(policy):
    result = measure.memory_child(policy.config.to_dict(), batch=2, precision="fp32", steps=1, device="cpu", threads=1)
    assert result["peak_rss_gib"] >= result["rss_before_step_gib"] > 0
    if result["step_peak_rss_gib"] is not None:  # Linux: the step's own high-water mark
        assert result["step_peak_rss_gib"] >= result["rss_before_step_gib"] * 0.9
        assert result["step_peak_rss_gib"] <= result["peak_rss_gib"] + 2 ** -10  # 1 MiB of page accounting
    assert result["peak_rss_gib"] >= result["build_peak_rss_gib"]


def test_bench_config_and_cli():
    from patchalign.cli import build_parser
    from patchalign.configuration import PolicyConfig

    assert inputs.bench_config("rlbench") == PolicyConfig(backbone_weights="random")
    assert inputs.bench_config("metaworld").backbone_weights == "random"
    with pytest.raises(ValueError, match="rlbench"):
        inputs.bench_config("no-such-config")
    args = build_parser().parse_args(["bench", "--what", "train,points", "--train-batches", "8,32"])
    assert args.func is bench_app.run_bench and args.what == ["train", "points"] and args.train_batches == [8, 32]
    with pytest.raises(SystemExit):
        build_parser().parse_args(["bench", "--what", "train,nonsense"])
