"""CALVIN (PyBullet): its data format and the evaluation against calvin_env.

- :mod:`.format`: the per-frame ``.npz`` files, language segments and the static camera
  (pybullet's projection), and the converter into an episode store (one dense episode per
  language segment).
- :mod:`.evaluate`: the paper's per-task trials and CALVIN's five-subtask chains, with CALVIN's
  own sequences and task oracle, through the shared loop of :mod:`patchalign.envs.runner`.
- :mod:`.sim`: calvin_env stepped with rendering only on demand, and branched for look-ahead.
- :mod:`.scene`, :mod:`.experts`: the scene's true state and the scripted experts on it.
- :mod:`.starts`, :mod:`.collect`: demonstration start states (never the evaluation's) and
  ``patchalign collect calvin``.
- :mod:`.oracle`: the closed-loop ceiling (``patchalign eval --oracle --benchmark calvin``).

``calvin_env`` is imported only inside the evaluation's env factory (docs/calvin.md).
"""
