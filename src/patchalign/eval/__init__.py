"""Evaluation: benchmark adapters and the shared report (method spec §7).

* :mod:`.report` - ``write_report(results, out_dir, title=...)``: the JSON,
  markdown table and bar chart every benchmark's evaluation writes.
* :mod:`.rlbench` - keypose evaluation in RLBench (CoppeliaSim), 25 episodes
  per task, up to 20 keyposes, motion planning between them.
* :mod:`.calvin` - trajectory evaluation in CALVIN (PyBullet), 25 trials per
  task, up to 360 steps.

Both adapters take the simulator as an injected ``env_factory`` (the real one
imports ``rlbench`` / ``calvin_env`` only when called), so their episode loops
are tested with small fakes of the same interface. What they share is the
policy's closed-loop face, :class:`patchalign.policy.closed_loop.ClosedLoop`
(gripper history, planning, action queue), and the one episode loop,
:func:`patchalign.benchmarks.runner.run_closed_loop`; Meta-World's rollout uses both too.

A *predictor* is any callable ``batch -> (B, L, 8)`` tensor taking the
canonical batch of ``docs/contracts.md`` (B = 1 here) and returning absolute
world poses ``xyz, quaternion xyzw, openness``; e.g.
``lambda b: policy.predict_action(b)``. If it has a ``reset()`` method, the
adapters call it at the start of every episode.
"""
