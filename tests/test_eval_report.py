"""The shared evaluation report: aggregation numbers, markdown, JSON, chart, atomicity."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from PIL import Image

from patchalign.envs.report import aggregate, population_std, render_markdown, write_report


def results_two_tasks() -> dict:
    return {
        "benchmark": "rlbench",
        "checkpoint": "runs/a/checkpoint",
        "seeds": [0, 1, 2],
        "tasks": {
            "close_jar": {"successes": [0.84, 0.80, 0.84], "episodes": 25},
            "open_drawer": {"successes": [1.0, 0.9, 0.8], "episodes": 25},
        },
        "meta": {"cameras": ["front"]},
    }


def test_aggregation_matches_hand_computed_numbers():
    agg = aggregate(results_two_tasks())
    jar, drawer = agg.tasks
    assert jar.mean == pytest.approx(0.82666667, abs=1e-8)
    # deviations 0.01333, -0.02667, 0.01333 -> sqrt((2 * 0.01333^2 + 0.02667^2) / 3)
    assert jar.std == pytest.approx(math.sqrt((2 * (0.04 / 3) ** 2 + (0.08 / 3) ** 2) / 3), abs=1e-12)
    assert drawer.mean == pytest.approx(0.9) and drawer.std == pytest.approx(math.sqrt(0.02 / 3), abs=1e-12)
    # Mean over tasks per seed: 0.92, 0.85, 0.82; the headline is their mean and spread.
    np.testing.assert_allclose(agg.per_seed_mean, [0.92, 0.85, 0.82], atol=1e-12)
    assert agg.mean == pytest.approx((jar.mean + drawer.mean) / 2, abs=1e-12)
    assert agg.std == pytest.approx(np.std([0.92, 0.85, 0.82]), abs=1e-12)
    assert population_std([0.5]) == 0.0


def test_markdown_reproduces_the_papers_rounding():
    # Table I's 3DDA close jar is 82.7 +- 1.9: what 84/80/84 give with ddof = 0.
    text = render_markdown(results_two_tasks(), title="RLBench single view")
    assert "| close_jar | 84.0 | 80.0 | 84.0 | 82.7 ± 1.9 |" in text
    assert "| open_drawer | 100.0 | 90.0 | 80.0 | 90.0 ± 8.2 |" in text
    assert "| **mean** | 92.0 | 85.0 | 82.0 | **86.3 ± 4.2** |" in text
    assert text.startswith("# RLBench single view") and "`runs/a/checkpoint`" in text


def test_reference_column():
    results = results_two_tasks()
    results["reference"] = {"name": "paper", "tasks": {"close_jar": 93.3}, "mean": 88.7}
    text = render_markdown(results, title="t")
    assert "| task | seed 0 | seed 1 | seed 2 | mean ± std | paper |" in text
    assert "| close_jar | 84.0 | 80.0 | 84.0 | 82.7 ± 1.9 | 93.3 |" in text
    assert "| open_drawer | 100.0 | 90.0 | 80.0 | 90.0 ± 8.2 |  |" in text
    assert text.rstrip().splitlines()[-3].endswith("| 88.7 |")


def test_write_report_writes_three_files_atomically(tmp_path):
    paths = write_report(results_two_tasks(), tmp_path / "eval", title="RLBench")
    assert set(paths) == {"json", "markdown", "plot"}
    data = json.loads(paths["json"].read_text())
    assert data["summary"]["mean"] == pytest.approx(0.8633333, abs=1e-6)
    assert data["summary"]["tasks"]["close_jar"]["std"] == pytest.approx(0.018856, abs=1e-6)
    assert data["meta"] == {"cameras": ["front"]} and data["tasks"]["open_drawer"]["episodes"] == 25
    assert "82.7 ± 1.9" in paths["markdown"].read_text()
    with Image.open(paths["plot"]) as img:
        assert img.format == "PNG" and img.size[0] > 300 and img.size[1] > 200
    assert sorted(p.name for p in (tmp_path / "eval").iterdir()) == ["results.json", "results.md", "results.png"]


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda r: r["tasks"]["close_jar"].update(successes=[0.8, 1.5, 0.8]), r"\[0, 1\]"),
        (lambda r: r["tasks"]["close_jar"].update(successes=[0.8, 0.9]), "one success rate per seed"),
        (lambda r: r.pop("seeds"), "missing key 'seeds'"),
        (lambda r: r.update(tasks={}), "non-empty"),
    ],
)
def test_malformed_results_are_refused_before_writing(tmp_path, change, message):
    results = results_two_tasks()
    change(results)
    with pytest.raises(ValueError, match=message):
        write_report(results, tmp_path / "eval", title="x")
    assert not (tmp_path / "eval").exists()
