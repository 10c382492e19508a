"""``patchalign failures``: what the failed episodes of Meta-World evaluations did, per task.

    patchalign failures --results runs/x/eval_metaworld                      # one evaluation
    patchalign failures --results patchalign=EVAL_A baseline=EVAL_B ceiling=EVAL_C --out DIR

Reads evaluation folders (``results.json`` of ``patchalign eval``; ``LABEL=DIR`` names a
column, the folder's name otherwise) and prints, per task, a table over the failed episodes
beside the successful ones, for every evaluation side by side: how many ended in each phase
(approach, grasp, transport, place; see ``patchalign.envs.metaworld.phases``), how many got
near the object, held or moved it, came within the goal's last centimetres and its tolerance
(with the median step), the closest and final object-to-goal and the final hand-to-object
distances (median and range). Writes ``failures.json`` and ``failures.md`` into ``--out``
(default: the first evaluation folder).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def run_failures(args: argparse.Namespace) -> int:
    from patchalign.envs.metaworld.failures import failure_report, load_evaluation, write_failures

    evaluations = [load_evaluation(spec) for spec in args.results]  # a bad report: a one-line error
    report = failure_report(evaluations)
    out = Path(args.out) if args.out else evaluations[0].path.parent
    paths = write_failures(report, out)
    print(paths["markdown"].read_text())
    print(f"wrote {paths['json']}, {paths['markdown']}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("failures", help="Meta-World: where the failed episodes of evaluations ended, per task",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--results", nargs="+", required=True, metavar="[LABEL=]EVAL_DIR",
                   help="evaluation folders (with results.json), side by side in the order given")
    p.add_argument("--out", help="folder for failures.json and failures.md (default: the first evaluation folder)")
    p.set_defaults(func=run_failures)
