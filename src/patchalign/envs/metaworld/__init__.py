"""Meta-World (v3, MuJoCo) for patchalign: tasks, environment, demos, rollouts.

- :mod:`.tasks`: the 50 task names, instructions, experts, the "medium" set
  and the workspace crop.
- :mod:`.env`: :class:`~.env.MetaWorldEnv`, a seeded environment whose
  observations are the canonical per-frame dict (rgb, depth, world point
  cloud, proprio, cameras).
- :mod:`.controller`: tracks absolute target positions with Meta-World's
  delta actions.
- :mod:`.collect`: scripted-expert demonstrations into an ``EpisodeStore``.
- :mod:`.rollout`: receding-horizon episodes of a predictor (the shared loop of
  :mod:`patchalign.envs.runner`), in parallel workers.
- :mod:`.evaluate`: a checkpoint or the ceiling on a task list, in the report format.
- :mod:`.oracle`: the closed-loop ceiling, a perfect learner of the training target.
- :mod:`.phases`: what an episode did, from the simulator's state (the phase it ended in).
- :mod:`.failures`: the failure report over evaluations (``patchalign failures``).
- :mod:`.defaults`: the view, image size and target, each defaulted once.
- :mod:`.seeds`: the disjoint seed spaces of collection and evaluation.
- :mod:`.cli`: ``patchalign collect metaworld``.

The extra is optional: this package imports metaworld (and mujoco) only
inside the functions that use it.
"""
