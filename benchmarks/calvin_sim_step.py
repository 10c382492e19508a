"""What one calvin_env step costs: both cameras rendered, the static camera only, no rendering.

    python benchmarks/calvin_sim_step.py --dataset-dir splits/D --steps 30 --rounds 3 \\
        --out benchmarks/results/calvin_sim_step.json

Three environments are built from the same split (static + gripper cameras, static only — what
the evaluation and the collector build —, and the render-free step of
``patchalign.envs.calvin.sim.CalvinSim``); each round runs ``--steps`` steps of the scripted
``open_drawer`` expert in each, interleaved, so load from other users falls on all alike.
Reported: the median over rounds of the seconds per step, and the 1-minute load average.
Needs calvin_env (docs/calvin.md).
"""

from __future__ import annotations

import argparse
import statistics
import time


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset-dir", required=True)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--out")
    args = parser.parse_args()

    from patchalign.envs.calvin.evaluate import CalvinEvalConfig, initial_states_from_calvin, make_calvin_env
    from patchalign.envs.calvin.experts import make_expert
    from patchalign.envs.calvin.sim import CalvinSim
    from patchalign.speed.timing import cpu_info, load_average

    config = CalvinEvalConfig(dataset_dir=args.dataset_dir)
    state = initial_states_from_calvin(["open_drawer"], 1)["open_drawer"][0]
    # One PyBullet connection per process: build, time and close one variant at a time, rounds
    # interleaving the variants.
    variants = {"static+gripper, rendered": (("static", "gripper"), True),
                "static, rendered": (("static",), True),
                "static, not rendered": (("static",), False)}
    times: dict[str, list[float]] = {name: [] for name in variants}
    loads = []
    for _ in range(args.rounds):
        for name, (cameras, render) in variants.items():
            sim = CalvinSim(make_calvin_env(config, cameras=cameras))
            sim.reset(state)
            expert = make_expert("open_drawer", sim.scene())
            started = time.perf_counter()
            for _ in range(args.steps):
                sim.step(expert.act(sim.scene()).calvin_action(), render=render)
            times[name].append((time.perf_counter() - started) / args.steps)
            sim.close()
        loads.append(load_average())
    result = {
        "command": "python benchmarks/calvin_sim_step.py " + " ".join(f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if v is not None),
        "cpu": cpu_info(),
        "load_1min": loads,
        "seconds_per_step": {name: statistics.median(v) for name, v in times.items()},
        "rounds": times,
    }
    for name, value in result["seconds_per_step"].items():
        print(f"{name:28s} {value * 1000:8.1f} ms/step")
    print(f"load {loads}")
    if args.out:
        from patchalign.atomic import write_json_atomic

        write_json_atomic(args.out, result, indent=2)


if __name__ == "__main__":
    main()
