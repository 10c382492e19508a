"""Start states of scripted CALVIN demonstrations, drawn as CALVIN's evaluation draws its own.

CALVIN's evaluation starts every sequence from one of 192 *initial conditions* (discrete: the
LED, the light bulb, the slider left or right, the drawer open or closed, where each block
stands), turned into a state by ``get_env_state_for_initial_condition`` (the blocks' table
slots and yaws drawn from a generator seeded by the condition, so one condition is one
state). The demonstrations start from the same kind of states, split from the evaluation's:

* **reserved**: every condition that a trial of the tasks protocol starts from
  (:func:`~.evaluate.calvin_trial_conditions` with 25 trials, for the paper's six tasks and
  the collected ones) is never a demonstration start (:func:`reserved_conditions`);
* **feasible**: of the others, those where CALVIN's own precondition of the task holds
  (calvin_models' ``multistep_sequences.tasks``); for ``stack_block``, whose precondition (a
  block in the hand) no condition has, the pairs (condition, lift) where a block lift is
  possible and stacking possible after it; the demonstration then starts after a scripted lift;
* **variants**: one condition gives one state, too few for 50 demonstrations of a task
  (18 to 45 conditions remain per task), so variant 0 of a condition is CALVIN's own state and
  variant v >= 1 redraws what CALVIN draws at random, by CALVIN's rule: which block takes which
  of the two table slots, and each block's yaw, uniform in (pi/2 - pi/8, pi/2 + pi/8).

Candidates come in a deterministic order (the feasible conditions shuffled by the collection
seed, all of variant 0, then all of variant 1, ...), each with a stable integer ``key`` (its
episode's ``seed`` in the store), so a collection resumes where it stopped.
"""

from __future__ import annotations

import itertools
import json
import zlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from patchalign.envs.calvin.evaluate import InitialState, calvin_sequences, calvin_trial_conditions
from patchalign.envs.calvin.format import PAPER_TASK_IDS

__all__ = [
    "CollectionStart",
    "EVALUATION_TRIALS",
    "calvin_precondition",
    "collection_starts",
    "condition_key",
    "reserved_conditions",
    "vary_scene",
]

# The tasks protocol's trials per task: the paper's 25.
EVALUATION_TRIALS = 25
# CALVIN's block yaw range (get_env_state_for_initial_condition).
_YAW_RANGE = (np.pi / 2 - np.pi / 8, np.pi / 2 + np.pi / 8)
# scene_obs layout: 2 doors, button, switch, 2 lights, then x, y, z, euler x, y, z of the red,
# blue and pink blocks.
_BLOCK_SLICES = {"red": slice(6, 12), "blue": slice(12, 18), "pink": slice(18, 24)}

Precondition = Callable[[str, Mapping[str, Any]], list[tuple[str, ...]]]


def condition_key(condition: Mapping[str, Any]) -> str:
    """A canonical string of an initial condition (its items, sorted)."""
    return json.dumps(sorted((str(k), v) for k, v in condition.items()))


@dataclass(frozen=True)
class CollectionStart:
    """One candidate start of a demonstration.

    Attributes:
        task: the CALVIN task id demonstrated.
        condition: CALVIN's initial condition.
        variant: 0 = CALVIN's own state of the condition; v >= 1 a redraw (module docstring).
        setup: task ids performed first, unrecorded (``stack_block``: a lift).
        state: the state to reset to.
        key: a stable id of (condition, setup, variant, and the seed for v >= 1).
    """

    task: str
    condition: dict[str, Any]
    variant: int
    setup: tuple[str, ...]
    state: InitialState
    key: int


def _start_key(condition: Mapping[str, Any], setup: Sequence[str], variant: int, seed: int) -> int:
    text = json.dumps({"condition": condition_key(condition), "setup": list(setup), "variant": variant,
                       "seed": seed if variant else None})
    return zlib.crc32(text.encode()) & 0x7FFFFFFF


def vary_scene(scene_obs: np.ndarray, condition: Mapping[str, Any], rng: np.random.Generator) -> np.ndarray:
    """Redraw CALVIN's random choices of a state (module docstring): the table slots of the
    blocks on the table (swapped with probability 1/2 when two stand there) and every block's
    yaw. Everything else is kept."""
    out = np.asarray(scene_obs, dtype=np.float64).copy()
    on_table = [c for c in _BLOCK_SLICES if condition.get(f"{c}_block") == "table"]
    if len(on_table) == 2 and rng.random() < 0.5:
        a, b = (_BLOCK_SLICES[c] for c in on_table)
        xy_a = out[a][:2].copy()
        out[a.start : a.start + 2] = out[b][:2]
        out[b.start : b.start + 2] = xy_a
    for part in _BLOCK_SLICES.values():
        out[part.start + 5] = rng.uniform(*_YAW_RANGE)
    return out


def calvin_precondition(lifts: Sequence[str] | None = None) -> Precondition:
    """``(task, condition) -> setups`` from CALVIN's own task preconditions (calvin_models'
    ``multistep_sequences.tasks``): ``[()]`` when the task can start from the condition,
    ``[(lift,), ...]`` for ``stack_block`` (the lifts after which stacking can start), ``[]``
    when neither.

    Args:
        lifts: the lift task ids allowed as setups (default: every ``lift_*`` one with an expert).
    """
    import importlib

    from patchalign.envs.calvin.evaluate import _calvin_evaluation_module
    from patchalign.envs.calvin.experts import EXPERT_TASKS

    _calvin_evaluation_module()  # imports calvin_agent.evaluation, stubbing its model modules if needed
    sequences = importlib.import_module("calvin_agent.evaluation.multistep_sequences")
    definitions, valid = sequences.tasks, sequences.valid_task
    lifts = tuple(lifts) if lifts is not None else tuple(t for t in EXPERT_TASKS if t.startswith("lift_"))

    def setups(task: str, condition: Mapping[str, Any]) -> list[tuple[str, ...]]:
        if task not in definitions:
            raise ValueError(f"CALVIN defines no precondition for {task!r}")
        if valid(dict(condition), definitions[task]):
            return [()]
        if task != "stack_block":
            return []
        found = []
        for lift in lifts:
            if any(valid(after, definitions[task]) for after in valid(dict(condition), definitions[lift])):
                found.append((lift,))
        return found

    return setups


def reserved_conditions(
    tasks: Sequence[str] = tuple(PAPER_TASK_IDS.values()),
    *,
    trials: int = EVALUATION_TRIALS,
    sequences: Sequence[tuple[Mapping[str, Any], Sequence[str]]] | None = None,
) -> set[str]:
    """:func:`condition_key` of every condition a tasks-protocol trial of ``tasks`` starts from."""
    chosen = calvin_trial_conditions(list(tasks), trials, sequences=sequences)
    return {condition_key(cond) for pairs in chosen.values() for cond, _ in pairs}


def collection_starts(
    task: str,
    *,
    seed: int = 0,
    sequences: Sequence[tuple[Mapping[str, Any], Sequence[str]]] | None = None,
    reserved: set[str] | None = None,
    precondition: Precondition | None = None,
    state_of: Callable[[Mapping[str, Any]], tuple[np.ndarray, np.ndarray]] | None = None,
    max_variants: int | None = None,
) -> Iterator[CollectionStart]:
    """The candidate starts of ``task``'s demonstrations, in their deterministic order.

    Args:
        task: a CALVIN task id.
        seed: the collection seed (the order of the conditions and the variants' draws).
        sequences: CALVIN's evaluation sequences (default :func:`~.evaluate.calvin_sequences`):
            their initial conditions are the pool.
        reserved: condition keys never used (default :func:`reserved_conditions` of the paper's
            six tasks and ``task``).
        precondition: ``(task, condition) -> setups`` (default :func:`calvin_precondition`).
        state_of: ``condition -> (robot_obs, scene_obs)`` (default CALVIN's
            ``get_env_state_for_initial_condition``).
        max_variants: stop after this many variants of each condition (default: no end).

    Raises:
        ValueError: no condition outside the reserved ones allows the task.
    """
    if sequences is None:
        sequences = calvin_sequences(1000)
    if reserved is None:
        reserved = reserved_conditions((*PAPER_TASK_IDS.values(), task), sequences=sequences)
    precondition = precondition or calvin_precondition()
    if state_of is None:
        from patchalign.envs.calvin.evaluate import _calvin_evaluation_module

        _, get_state = _calvin_evaluation_module()
        state_of = lambda cond: get_state(dict(cond))  # noqa: E731
    pool = {condition_key(cond): dict(cond) for cond, _ in sequences}
    candidates = [(pool[k], setup) for k in sorted(pool) if k not in reserved for setup in precondition(task, pool[k])]
    if not candidates:
        raise ValueError(f"no CALVIN initial condition outside the {len(reserved)} reserved for evaluation allows "
                         f"{task!r}")
    order = np.random.default_rng([int(seed), zlib.crc32(task.encode())]).permutation(len(candidates))
    for variant in itertools.count() if max_variants is None else range(max_variants):
        for index in order:
            condition, setup = candidates[index]
            robot_obs, scene_obs = (np.asarray(a, dtype=np.float64) for a in state_of(condition))
            key = _start_key(condition, setup, variant, seed)
            if variant:
                scene_obs = vary_scene(scene_obs, condition, np.random.default_rng(key))
            yield CollectionStart(task, condition, variant, tuple(setup), InitialState(robot_obs, scene_obs, tuple(setup)),
                                  key)
