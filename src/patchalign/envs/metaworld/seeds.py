"""Disjoint seed spaces for demonstration collection and evaluation.

A policy evaluated on the object layouts it was trained on would report a
success rate that means nothing. Every Meta-World episode seed is therefore
derived here, and only here, from (purpose, base seed, episode index), by a
map that is one-to-one: a collection seed can never equal an evaluation
seed, whatever base seeds the two runs use.
"""

from __future__ import annotations

import numbers
from typing import Literal

Purpose = Literal["collect", "eval"]

PURPOSES: tuple[str, ...] = ("collect", "eval")
# Episodes per (purpose, base seed); indices must stay below it.
EPISODES_PER_SPACE = 1_000_000


def episode_seed(purpose: Purpose, seed: int, index: int) -> int:
    """The env seed of episode ``index`` of a run with base seed ``seed``.

    ``(seed * 2 + p) * 1_000_000 + index`` with ``p`` = 0 for "collect" and 1
    for "eval": distinct arguments always give distinct seeds.

    Args:
        purpose: ``"collect"`` (expert demonstrations) or ``"eval"`` (policy rollouts).
        seed: the run's base seed, >= 0.
        index: the episode's index within the run, in [0, 1_000_000).

    Raises:
        ValueError: for an unknown purpose or out-of-range numbers.
    """
    if purpose not in PURPOSES:
        raise ValueError(f"purpose must be one of {PURPOSES}, got {purpose!r}")
    for name, value in (("seed", seed), ("index", index)):
        if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 0:
            raise ValueError(f"{name} must be a non-negative int, got {value!r}")
    seed, index = int(seed), int(index)
    if index >= EPISODES_PER_SPACE:
        raise ValueError(f"index must be < {EPISODES_PER_SPACE}, got {index}")
    return (seed * len(PURPOSES) + PURPOSES.index(purpose)) * EPISODES_PER_SPACE + index


def seed_origin(env_seed: int) -> tuple[str, int, int]:
    """Inverse of :func:`episode_seed`: ``(purpose, base seed, index)``."""
    if isinstance(env_seed, bool) or not isinstance(env_seed, numbers.Integral) or env_seed < 0:
        raise ValueError(f"env_seed must be a non-negative int, got {env_seed!r}")
    space, index = divmod(int(env_seed), EPISODES_PER_SPACE)
    seed, purpose = divmod(space, len(PURPOSES))
    return PURPOSES[purpose], seed, index
