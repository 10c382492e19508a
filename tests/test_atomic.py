"""Atomic writes, and training runs that are finished exactly once."""

import json

import pytest

from patchalign.atomic import atomic_write, write_json_atomic


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "sub" / "results.json"
    write_json_atomic(path, {"a": 1})

    def broken(tmp):
        tmp.write_text('{"a": ')  # half-written, then the writer dies
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError, match="killed"):
        atomic_write(path, broken)
    assert json.loads(path.read_text()) == {"a": 1}
    assert sorted(p.name for p in path.parent.iterdir()) == ["results.json"]


def test_fit_once_marks_only_runs_that_ended_on_their_own(tmp_path, monkeypatch):
    from patchalign.train import trainer

    outcomes = iter([{"step": 3, "stopped_by": "signal"}, {"step": 5, "stopped_by": "max_steps"}])
    built = []

    class FakeTrainer:
        def __init__(self, config, run_dir, resume=None):
            built.append(resume)

        def fit(self):
            return next(outcomes)

    monkeypatch.setattr(trainer, "Trainer", FakeTrainer)
    run = tmp_path / "run"
    assert trainer.fit_once(None, run)["stopped_by"] == "signal"
    assert not (run / trainer.SUMMARY_NAME).exists()  # interrupted: not final
    assert trainer.fit_once(None, run)["step"] == 5
    assert json.loads((run / trainer.SUMMARY_NAME).read_text())["step"] == 5
    assert trainer.fit_once(None, run)["step"] == 5  # finished: not rerun
    assert len(built) == 2
