"""benchmarks/time_to_success.py's process runner: a failing job or a SIGTERM to the script stops
the jobs still running (they would otherwise train or evaluate on, unseen, after the script is gone)."""

import os
import signal
import subprocess
import sys
import time

import pytest

from conftest import load_benchmark_script


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie still answers kill(0); it has ended all the same.
    try:
        with open(f"/proc/{pid}/stat") as handle:
            return handle.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:  # reaped between the two looks
        return False


def test_a_failing_job_stops_the_others_and_names_its_log(tmp_path):
    tts = load_benchmark_script("time_to_success")
    pid_file = tmp_path / "sleeper.pid"
    sleeper = [sys.executable, "-c", f"import os, time; open({str(pid_file)!r}, 'w').write(str(os.getpid())); "
                                     "time.sleep(120)"]
    failing = [sys.executable, "-c", "import time, sys; time.sleep(3); sys.exit(3)"]
    with pytest.raises(SystemExit, match=r"failing failed \(exit 3\); see .*failing.log"):
        tts.run_processes([("sleeper", sleeper, tmp_path / "sleeper.log"),
                           ("failing", failing, tmp_path / "failing.log")], jobs=2)
    assert not _alive(int(pid_file.read_text()))


def test_sigterm_to_the_script_stops_its_jobs(tmp_path):
    pid_file = tmp_path / "sleeper.pid"
    script = f"""
import sys
sys.path.insert(0, {str(os.path.dirname(__file__))!r})
from conftest import load_benchmark_script
tts = load_benchmark_script("time_to_success")
from pathlib import Path
sleeper = [sys.executable, "-c", "import os, time; open({str(pid_file)!r}, 'w').write(str(os.getpid())); time.sleep(120)"]
tts.run_processes([("sleeper", sleeper, Path({str(tmp_path / 'sleeper.log')!r}))], jobs=1)
"""
    proc = subprocess.Popen([sys.executable, "-c", script])
    deadline = time.monotonic() + 60
    while not (pid_file.is_file() and pid_file.read_text()) and time.monotonic() < deadline:
        time.sleep(0.2)
    child = int(pid_file.read_text())
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=30) == 128 + signal.SIGTERM
    deadline = time.monotonic() + 10
    while _alive(child) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _alive(child)
