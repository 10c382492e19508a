"""benchmarks/gpu_train_check.py: the paper-scale training check runs end to end (on a CPU, tiny) and
reports every field its BENCHMARKS.md table needs; without CUDA it refuses --device cuda by name."""

import json

import pytest

from conftest import load_benchmark_script


@pytest.mark.slow
def test_the_gpu_check_trains_each_batch_size_in_its_own_process(tmp_path):
    out = tmp_path / "check.json"
    check = load_benchmark_script("gpu_train_check")
    status = check.main(["--device", "cpu", "--image-size", "64", "--batches", "2,3", "--steps", "2", "--warmup", "1",
                         "--episodes", "3", "--num-workers", "0", "--precision", "fp32", "--out", str(out)])
    payload = json.loads(out.read_text())
    assert status == 0, payload["results"]
    assert [r["batch"] for r in payload["results"]] == [2, 3]
    for r in payload["results"]:
        assert r["steps_timed"] == 2 and r["last_step"] == 3 and r["stopped_by"] == "max_steps"
        assert r["samples_per_s"] == pytest.approx(r["batch"] / r["step_s"])
        assert r["step_s_min"] <= r["step_s"] <= r["step_s_max"] and r["peak_rss_gib"] > 0
    assert payload["machine"]["cpu"]["cpu"]  # the CPU model, where no GPU is named
    table = check.format_table(payload)
    assert table.count("\n| 2 |") == 1 and table.count("\n| 3 |") == 1


def test_the_gpu_check_refuses_cuda_where_there_is_none(tmp_path):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    check = load_benchmark_script("gpu_train_check")
    with pytest.raises(SystemExit, match="no CUDA device"):
        check.main(["--out", str(tmp_path / "x.json")])
