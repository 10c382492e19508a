"""benchmarks/step_parts.py: every part of a training step is timed and written, for each kind of variant."""

import json
import sys

import pytest

from conftest import load_benchmark_script
from patchalign.data import make_synthetic_store

TINY = ["model.image_size=32", "model.num_points=128", "model.region_size=8", "model.region_dim=16",
        "model.embedding_dim=24", "model.max_instruction_tokens=8", "optim.batch_size=2"]

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.mark.parametrize("fusion", ["patchalign", "baseline"])
def test_step_parts_times_every_part(tmp_path, monkeypatch, fusion):
    store = tmp_path / "store"
    make_synthetic_store(store, episodes=3, image_size=32, num_frames=6, mode="keyframe", tasks=("reach_red",))
    out = tmp_path / "parts.json"
    argv = ["step_parts.py", "--store", str(store), "--preset", "smoke", "--fusion", fusion, "--steps", "2",
            "--warmup", "1", "--out", str(out)]
    for item in TINY:
        argv += ["--set", item]
    monkeypatch.setattr(sys, "argv", argv)
    load_benchmark_script("step_parts").main()
    result = json.loads(out.read_text())
    parts = result["medians_s"]
    whole = {"step_s", "load", "prepare", "forward", "backward", "clip", "optimizer", "ema"}
    assert whole <= parts.keys() and all(parts[name] > 0 for name in whole)
    # The region branch's grouping is timed for the variant that has one, and only for it.
    assert ("forward: subset + FPS + kNN (no autograd)" in parts) == (fusion == "patchalign")
    assert result["sum_of_parts_s"] == pytest.approx(sum(parts[name] for name in whole - {"step_s"}))
    assert result["fusion"] == fusion and result["cpu"]
