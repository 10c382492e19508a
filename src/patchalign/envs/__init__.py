"""The simulated benchmarks (environments, experts, rollouts, readers): one folder each, and what they share.

* :mod:`.metaworld` - the MuJoCo environment and its views, the scripted experts and
  demonstration collection, the closed-loop ceiling (oracle), the rollout and its evaluation.
* :mod:`.rlbench` - RLBench's data formats and their converters, and the keypose evaluation
  in CoppeliaSim.
* :mod:`.calvin` - CALVIN's data format and its converter, and the evaluation against
  calvin_env (the paper's per-task trials and CALVIN's chains).

Shared by all three: :mod:`.runner` (the one closed-loop episode loop; the policy side is
:class:`patchalign.policy.closed_loop.ClosedLoop`), :mod:`.predictors` (a checkpoint loaded
lazily per process), :mod:`.report` (the results JSON, table and chart every evaluation
writes), :mod:`.conversion` (what the converters share), and for the simulators
:mod:`.rendering` (MuJoCo cameras and RGB-D), :mod:`.video` and :mod:`.gl_order` (the import
order that keeps EGL and triton apart).

Each benchmark is an optional extra: importing ``patchalign`` or this package never imports a
simulator. Simulators are imported inside the functions that need them, and a missing install
raises an error naming the extra to install.
"""
