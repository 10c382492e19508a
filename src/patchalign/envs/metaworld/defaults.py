"""Meta-World defaults, each set here once, in a module without imports so that the command
line can show them without loading torch or a simulator.

What the env renders and demonstration collection records unless told otherwise is what the
``metaworld_cpu`` preset trains on: 3D Diffusion Policy's view (``corner2_dp3``) at 128², and
the executable target (``commanded``: the expert's setpoints and gripper effort, see
:mod:`.collect`).
"""

ACTION_TARGETS: tuple[str, ...] = ("next_pose", "commanded")
DEFAULT_CAMERAS: tuple[str, ...] = ("corner2_dp3",)
DEFAULT_ACTION_TARGET = "commanded"
DEFAULT_IMAGE_SIZE = 128
