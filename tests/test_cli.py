"""The command line: every job is registered, and building the parser stays light."""

import subprocess
import sys


def test_parser_lists_every_job_without_importing_torch_or_simulators():
    code = (
        "import sys; from patchalign.cli import build_parser; p = build_parser(); "
        "names = sorted(p._subparsers._group_actions[0].choices); print(','.join(names)); "
        "heavy = [m for m in ('torch', 'zarr', 'mujoco', 'metaworld', 'open_clip') if m in sys.modules]; "
        "print('heavy=' + ','.join(heavy))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    jobs = set(out[0].split(","))
    assert {"collect", "convert", "train", "eval", "ablate", "viz", "bench", "demo"} <= jobs, jobs
    assert out[1] == "heavy=", out[1]  # --help must not pay for torch (~3 s) or need a simulator
