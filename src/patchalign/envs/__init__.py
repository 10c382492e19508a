"""Simulated benchmarks: environments, demonstration collection and rollouts.

Each benchmark lives in its own sub-package (``patchalign.envs.metaworld``)
and is an optional extra: importing ``patchalign`` or this package never
imports a simulator. The simulator is imported inside the functions that
need it, and a missing install raises an error naming the extra to install.

:mod:`patchalign.envs.rendering` holds the MuJoCo camera and RGB-D
rendering code shared by the MuJoCo-based benchmarks.
"""
