"""Start-up cost: importing the policy against importing torch alone, in fresh interpreters.

Each statement runs in its own ``python -c`` process (wall clock, interpreter start included),
the statements alternating, ``--repeats`` rounds; medians and the ratio to ``import torch``.

    python benchmarks/import_time.py --repeats 7 --out benchmarks/results/speed-import-time/import_time.json
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

from patchalign.atomic import write_json_atomic
from patchalign.speed.timing import cpu_info, load_average

STATEMENTS = {
    "python": "pass",
    "torch": "import torch",
    "policy module": "import patchalign.policy.modeling",
    "policy module + diffusers (as before diffusers was lazy)": "import diffusers, patchalign.policy.modeling",
    "eval CLI module": "import patchalign.apps.evaluate",
    "policy built (tiny, random CLIP)": (
        "import logging; logging.disable(logging.WARNING);"
        "from patchalign.policy.modeling import PatchAlignPolicy; from patchalign.configuration import PolicyConfig;"
        "PatchAlignPolicy(PolicyConfig(backbone_weights='random', image_size=64, embedding_dim=48, num_heads=4))"
    ),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    times: dict[str, list[float]] = {name: [] for name in STATEMENTS}
    loads = [load_average()]
    for _ in range(args.repeats):
        for name, statement in STATEMENTS.items():
            tic = time.perf_counter()
            subprocess.run([sys.executable, "-c", statement], check=True, env={"OMP_NUM_THREADS": "1",
                           "HF_HUB_OFFLINE": "1", "PATH": "/usr/bin:/bin"}, stderr=subprocess.DEVNULL)
            times[name].append(time.perf_counter() - tic)
        loads.append(load_average())
    torch_median = statistics.median(times["torch"])
    rows = {name: {"median_s": round(statistics.median(t), 3), "min_s": round(min(t), 3),
                   "ratio_to_torch": round(statistics.median(t) / torch_median, 2)} for name, t in times.items()}
    for name, row in rows.items():
        print(f"{name:58s} median {row['median_s']:6.2f} s  min {row['min_s']:6.2f} s  {row['ratio_to_torch']:4.2f}x torch")
    payload = {**cpu_info(), "repeats": args.repeats, "load_average": [min(loads), max(loads)],
               "python": sys.version.split()[0], "rows": rows}
    if args.out:
        write_json_atomic(args.out, payload)


if __name__ == "__main__":
    main()
