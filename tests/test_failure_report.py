"""``patchalign failures``: the per-task tables from hand-made results, several evaluations side by
side, and reports written before episodes had records (envs/metaworld/failures.py)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from patchalign.envs.metaworld.failures import failure_report, load_evaluation, render_failures_markdown, write_failures
from patchalign.envs.report import render_markdown, write_report

REPO = Path(__file__).resolve().parents[1]
# A report of the ceiling from before episodes had records (checked in).
OLD_REPORT = REPO / "results" / "metaworld-ceiling-commanded-vs-measured" / "ceiling_commanded"


def record(phase, *, near=None, grasp=None, close=None, within=None, closest=0.3, final=0.4, hand=0.05,
           closed=None, held=None, family="push"):
    return {"phase": phase, "rule": "soccer-v3", "family": family, "goal_distance": "info", "near_step": near,
            "grasp_step": grasp, "close_step": close, "within_tolerance_step": within, "gripper_closed_step": closed,
            "min_object_to_goal": closest, "min_object_to_goal_step": 0, "final_object_to_goal": final,
            "min_hand_to_object": hand, "final_hand_to_object": hand, "final_hand": [0, 0, 0],
            "final_object": [0, 0, 0], "final_goal": [0, 0, 0], "final_openness": 1.0, "held_at_end": held,
            "info_final": {}}


def results_with(records_by_task: dict, steps_by_task: dict, success_by_task: dict, checkpoint="ckpt") -> dict:
    tasks = {}
    for task, records in records_by_task.items():
        n = len(records)
        success_steps = [s - 1 if ok else None for s, ok in zip(steps_by_task[task], success_by_task[task])]
        run = {"task": task, "episodes": n, "successes": sum(success_by_task[task]),
               "success_rate": sum(success_by_task[task]) / n, "seeds": list(range(1000, 1000 + n)),
               "steps": steps_by_task[task], "success_steps": success_steps, "videos": [], "diagnostics": records}
        tasks[task] = {"successes": [run["success_rate"]], "episodes": n, "runs": [run]}
    return {"benchmark": "metaworld", "checkpoint": checkpoint, "seeds": [0], "tasks": tasks, "meta": {}}


SOCCER = [
    record("transport", near=10, grasp=16, closest=0.20, final=0.60, hand=0.07, closed=5),
    record("transport", near=12, grasp=18, closest=0.13, final=0.70, hand=0.05, closed=5),
    record("approach", closest=0.25, final=0.25, hand=0.30),
    record("success", near=11, grasp=17, close=50, within=60, closest=0.06, final=0.06, hand=0.04, closed=5),
]
SOCCER_STEPS = [300, 300, 300, 61]
SOCCER_OK = [False, False, False, True]


@pytest.fixture
def eval_dir(tmp_path):
    write_report(results_with({"soccer-v3": SOCCER}, {"soccer-v3": SOCCER_STEPS}, {"soccer-v3": SOCCER_OK}),
                 tmp_path / "patchalign", title="t")
    return tmp_path / "patchalign"


def table_rows(markdown: str, task: str) -> dict[str, list[str]]:
    """``{row label: cells}`` of the task's table."""
    lines = markdown.split(f"### {task}", 1)[1].split("\n\n", 2)[1].splitlines()
    rows = {}
    for line in lines[2:]:
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        rows[cells[0]] = cells[1:]
    return rows


def test_the_task_table_counts_phases_and_gives_medians_and_ranges(eval_dir):
    report = failure_report([load_evaluation(eval_dir)])
    group = report["tasks"]["soccer-v3"]["evaluations"]["patchalign"]
    assert group["episodes"] == 4 and group["successes"] == 1
    failed = group["failed"]
    assert failed["phases"] == {"approach": 1, "grasp": 0, "transport": 2, "place": 0, "success": 0}
    assert failed["near_step"] == {"count": 2, "median_step": 11.0}
    assert failed["final_object_to_goal"] == {"median": 0.60, "min": 0.25, "max": 0.70}
    rows = table_rows(render_failures_markdown(report), "soccer-v3")
    assert rows["episodes"] == ["3", "1"]
    assert rows["ended in transport"] == ["2", "-"] and rows["ended in approach"] == ["1", "-"]
    assert rows["got near the object (median step)"] == ["2 (step 11)", "1 (step 11)"]
    assert rows["moved the object (median step)"] == ["2 (step 17)", "1 (step 17)"]
    assert rows["within the success tolerance (median step)"] == ["0", "1 (step 60)"]
    assert rows["closest object-to-goal, cm: median [range]"] == ["20.0 [13.0-25.0]", "6.0 [6.0-6.0]"]
    assert rows["final hand-to-object, cm: median [range]"] == ["7.0 [5.0-30.0]", "4.0 [4.0-4.0]"]
    assert rows["gripper closed at some step"] == ["2", "1"] and rows["episode steps, median"] == ["300", "61"]
    assert "held at the end" not in rows  # a push task


def test_several_evaluations_stand_side_by_side_with_their_labels(eval_dir, tmp_path):
    baseline = results_with({"soccer-v3": SOCCER[2:], "sweep-into-v3": [record("grasp", near=30)]},
                            {"soccer-v3": SOCCER_STEPS[2:], "sweep-into-v3": [300]},
                            {"soccer-v3": SOCCER_OK[2:], "sweep-into-v3": [False]})
    write_report(baseline, tmp_path / "b", title="t")
    report = failure_report([load_evaluation(eval_dir), load_evaluation(f"baseline={tmp_path / 'b'}")])
    assert [e["label"] for e in report["evaluations"]] == ["patchalign", "baseline"]
    text = render_failures_markdown(report)
    header = text.split("### soccer-v3", 1)[1].split("\n\n", 2)[1].splitlines()[0]
    assert header == "|  | patchalign: failed | patchalign: succeeded | baseline: failed | baseline: succeeded |"
    assert table_rows(text, "soccer-v3")["ended in approach"] == ["1", "-", "1", "-"]
    # A task only one evaluation has gets only its columns; the summary marks the other absent.
    assert table_rows(text, "sweep-into-v3")["ended in grasp"] == ["1", "-"]
    assert "| sweep-into-v3 | - | 0/1 | - | 1 (0/1/0/0) |" in text
    assert "| soccer-v3 | 1/4 | 1/2 | 3 (1/0/2/0) | 1 (1/0/0/0) |" in text
    paths = write_failures(report, tmp_path / "out")
    assert json.loads(paths["json"].read_text()) == json.loads(json.dumps(report))
    assert paths["markdown"].read_text() == text
    failed = report["tasks"]["soccer-v3"]["evaluations"]["baseline"]["failed_episodes"]
    assert failed == [{"seed": 1000, "steps": 300, "phase": "approach", "near_step": None, "grasp_step": None,
                       "close_step": None, "min_object_to_goal": 0.25, "final_object_to_goal": 0.25,
                       "final_hand_to_object": 0.3, "final_hand": [0, 0, 0], "final_object": [0, 0, 0],
                       "final_goal": [0, 0, 0]}]


def test_a_grasp_task_reports_held_episodes():
    records = [record("transport", near=5, grasp=9, held=False, family="grasp"),
               record("place", near=5, grasp=9, close=40, held=True, family="grasp")]
    results = results_with({"basketball-v3": records}, {"basketball-v3": [300, 300]}, {"basketball-v3": [False, False]})
    from patchalign.envs.metaworld.failures import Evaluation

    text = render_failures_markdown(failure_report([Evaluation("a", Path("a"), results)]))
    rows = table_rows(text, "basketball-v3")
    assert rows["held the object (median step)"] == ["2 (step 9)", "-"]
    assert rows["held at the end"] == ["1", "-"] and rows["ended in place"] == ["1", "-"]
    assert "(grasp family: near <= 5.0 cm, success within 8.0 cm)" in text


def test_a_report_from_before_the_records_still_loads():
    """The ceiling's checked-in report: successes and failures count, the rest reads n/a."""
    evaluation = load_evaluation(OLD_REPORT)
    report = failure_report([evaluation])
    soccer = report["tasks"]["soccer-v3"]["evaluations"]["ceiling_commanded"]
    assert (soccer["episodes"], soccer["successes"]) == (10, 7) and soccer["failed"]["diagnosed"] == 0
    text = render_failures_markdown(report)
    rows = table_rows(text, "soccer-v3")
    assert rows["episodes"] == ["3", "7"] and rows["ended in transport"] == ["n/a", "-"]
    assert rows["got near the object (median step)"] == ["n/a", "n/a"] and rows["episode steps, median"][0] == "500"
    assert "No per-episode records in ceiling_commanded" in text
    assert "| soccer-v3 | 7/10 | 3 (n/a) |" in text
    # The evaluation report of old results is unchanged: no phase table without records.
    results = json.loads((OLD_REPORT / "results.json").read_text())
    assert "phase they ended in" not in render_markdown(results, title="old")


def test_the_evaluation_report_counts_failed_episodes_by_phase(eval_dir):
    text = (eval_dir / "results.md").read_text()
    assert "| task | failed | approach | grasp | transport | place |" in text
    assert "| soccer-v3 | 3 | 1 | 0 | 2 | 0 |" in text


def test_bad_input_is_refused_with_its_reason(tmp_path, eval_dir):
    with pytest.raises(FileNotFoundError, match="no evaluation report"):
        load_evaluation(tmp_path / "nothing")
    (tmp_path / "calvin").mkdir()
    (tmp_path / "calvin" / "results.json").write_text(json.dumps({"benchmark": "calvin", "tasks": {}}))
    with pytest.raises(ValueError, match="reads Meta-World evaluations"):
        load_evaluation(tmp_path / "calvin")
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(ValueError, match="not a JSON report"):
        load_evaluation(tmp_path / "broken.json")
    (tmp_path / "noruns.json").write_text(json.dumps({"benchmark": "metaworld", "tasks": {"a": {"successes": [1]}}}))
    with pytest.raises(ValueError, match="no per-episode runs"):
        load_evaluation(tmp_path / "noruns.json")
    with pytest.raises(ValueError, match="labels must differ"):
        failure_report([load_evaluation(eval_dir), load_evaluation(eval_dir)])


def test_the_command_prints_and_writes_the_report(eval_dir, tmp_path, capsys):
    from patchalign.cli import main

    assert main(["failures", "--results", str(eval_dir), f"old={OLD_REPORT}", "--out", str(tmp_path / "f")]) == 0
    printed = capsys.readouterr().out
    assert "### soccer-v3" in printed and "| patchalign: failed | patchalign: succeeded | old: failed |" in printed
    assert (tmp_path / "f" / "failures.md").is_file() and (tmp_path / "f" / "failures.json").is_file()
    assert main(["failures", "--results", str(eval_dir)]) == 0  # default: next to the first report
    assert (eval_dir / "failures.md").is_file()
    assert main(["failures", "--results", str(tmp_path / "missing")]) == 2  # a user's mistake: one line
    assert "patchalign failures: error: no evaluation report" in capsys.readouterr().err
