"""RLBench (CoppeliaSim): its data formats and the keypose evaluation.

- :mod:`.format`: the layouts and conventions (poses, quaternion order, colours) the readers
  share; :mod:`.packaged`: 3D Diffuser Actor's packaged demos (``.dat``); :mod:`.raw`: raw
  RLBench demos (``low_dim_obs.pkl`` + PNGs, depth decoding, cameras); :mod:`.instructions`:
  their instruction files. Each converts into an episode store of keyframe episodes.
- :mod:`.evaluate`: 25 test episodes per task, up to 20 keyposes reached by RLBench's motion
  planner, through the shared loop of :mod:`patchalign.envs.runner`.

``rlbench`` itself (and PyRep, CoppeliaSim) is imported only inside the evaluation's env factory.
"""
