"""Start-up cost: importing the policy against importing torch alone, in fresh interpreters.

Each statement runs in its own ``python -c`` process (wall clock, interpreter start included),
the statements alternating, ``--repeats`` rounds; medians and the ratio to ``import torch``.

    python benchmarks/import_time.py --repeats 7 --out benchmarks/results/import_time.json
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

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


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def load_average() -> float:
    try:
        return float(Path("/proc/loadavg").read_text().split()[0])
    except OSError:
        return float("nan")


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
    payload = {"cpu": cpu_model(), "repeats": args.repeats, "load_average": [min(loads), max(loads)],
               "python": sys.version.split()[0], "rows": rows}
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.out.with_suffix(".tmp")
        tmp.write_text(json.dumps(payload, indent=2))
        tmp.replace(args.out)


if __name__ == "__main__":
    main()
