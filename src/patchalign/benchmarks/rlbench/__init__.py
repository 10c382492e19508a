"""RLBench (CoppeliaSim): its data formats and the keypose evaluation.

- :mod:`.format`: 3D Diffuser Actor's packaged demos (``.dat``), raw RLBench demos
  (``low_dim_obs.pkl`` + PNGs), their instruction files, and the converters into an
  episode store (keyframe episodes).
- :mod:`.evaluate`: 25 test episodes per task, up to 20 keyposes reached by RLBench's motion
  planner, through the shared loop of :mod:`patchalign.benchmarks.runner`.

``rlbench`` itself (and PyRep, CoppeliaSim) is imported only inside the evaluation's env factory.
"""
