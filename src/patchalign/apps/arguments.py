"""Argument types shared by the sub-commands: comma-separated lists checked at parse time.

A malformed value is an argparse usage error (``patchalign eval: error: argument --seeds:
...``, status 2) before any work starts, not a ``ValueError`` from ``int()`` minutes in.
"""

from __future__ import annotations

import argparse


def _ints(text: str, *, least: int, what: str) -> list[int]:
    try:
        values = [int(v) for v in str(text).split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values or any(v < least for v in values):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return values


def natural_list(text: str) -> list[int]:
    """``"0,1,2"`` -> ``[0, 1, 2]``: seeds or steps, integers >= 0."""
    return _ints(text, least=0, what="comma-separated integers >= 0")


def percent_list(text: str) -> list[float]:
    """``"30,40,50"`` -> ``[30.0, 40.0, 50.0]``: success levels in %, each in (0, 100]."""
    try:
        values = [float(v) for v in str(text).split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated percentages, got {text!r}") from None
    if not values or any(not 0 < v <= 100 for v in values):
        raise argparse.ArgumentTypeError(f"expected comma-separated percentages in (0, 100], got {text!r}")
    return values


def positive_int_list(text: str) -> list[int]:
    """``"8,32"`` -> ``[8, 32]``: sizes or counts, integers >= 1."""
    return _ints(text, least=1, what="comma-separated positive integers")
