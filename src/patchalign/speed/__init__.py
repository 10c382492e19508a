"""Speed and memory measurement: the library under ``patchalign bench`` and ``benchmarks/``.

- :mod:`.inputs`: benchmark configurations, synthetic batches on a table scene, the training
  step and its optimiser, autocast;
- :mod:`.timing`: interleaved timing (medians, the load average beside each group);
- :mod:`.measure`: the measurements themselves (train, predict, points, memory in a fresh
  subprocess, per-module profile), the results table and the source state.

Every figure is a median of repeated runs; variants that are compared run interleaved. Compare
rows of one run, as ratios (BENCHMARKS.md).
"""
