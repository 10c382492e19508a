"""calvin_env driven step by step, rendering only what is needed, and branched for look-ahead.

The evaluation, the demonstration collector and the closed-loop ceiling talk to the simulator
through :class:`CalvinSim`, a thin layer over calvin_env's ``PlayTableSimEnv``:

* ``step(action, render=...)``: calvin_env's ``step`` renders every camera on every step
  (the static camera costs ~0.1-0.2 s on a CPU with Mesa's software EGL; the physics of one
  step, 8 PyBullet sub-steps, ~5 ms). Without ``render`` the step does what calvin_env's does
  (the robot's action, ``action_repeat`` sub-steps, the buttons' and switches' update) and
  returns the state observation only. A policy needs images only on the steps before it
  plans; the collector renders every recorded frame.
* ``reset(state)``: calvin_env's reset plus the gripper command, which ``Robot.reset`` leaves
  as the previous episode ended (docs/calvin.md).
* ``branch()``: a context in which the simulation may be stepped freely and is restored on
  exit (PyBullet's ``saveState`` / ``restoreState`` plus the Python-side state calvin_env
  keeps: the gripper command, buttons', switches' and lights' logical states). The ceiling
  rolls the expert forward in a branch at every plan.
* ``scene()``: the privileged :class:`~.scene.SceneState` the experts read.

An env without calvin_env's internals (the tests' fakes of its interface) is stepped through
its own ``step``; an object that already has this class's methods is used as it is
(:func:`as_sim`).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, Protocol

import numpy as np

from patchalign.envs.calvin.format import CalvinStaticCamera
from patchalign.envs.calvin.scene import SceneState, read_scene

__all__ = ["CalvinSim", "Sim", "as_sim"]


class Sim(Protocol):
    """What the evaluation, the collector and the ceiling need of a CALVIN simulator."""

    camera: CalvinStaticCamera

    def reset(self, state: Any) -> dict[str, Any]: ...

    def step(self, action: Any, *, render: bool) -> tuple[dict[str, Any], dict[str, Any]]: ...

    def get_info(self) -> dict[str, Any]: ...

    def scene(self) -> SceneState: ...

    def branch(self) -> Any: ...

    def close(self) -> None: ...


def static_camera_of(env: Any, name: str = "static") -> CalvinStaticCamera:
    """The env camera called ``name`` as a :class:`CalvinStaticCamera`."""
    cams = list(getattr(env, "cameras", None) or [])
    names = [getattr(cam, "name", None) for cam in cams]
    if name not in names:
        raise ValueError(f"CALVIN env has no camera named {name!r} (its cameras: {names}); "
                         "set CalvinEvalConfig.static_camera")
    cam = cams[names.index(name)]
    return CalvinStaticCamera.from_pybullet(cam.viewMatrix, cam.fov, cam.width, cam.height, source=f"env camera {name!r}")


class CalvinSim:
    """A calvin_env ``PlayTableSimEnv`` (or a fake of its interface) as a :class:`Sim`.

    Args:
        env: the environment.
        static_camera: the name of the camera the policy sees.
    """

    def __init__(self, env: Any, static_camera: str = "static") -> None:
        self.env = env
        self.static_camera = static_camera
        self.camera = static_camera_of(env, static_camera)
        # calvin_env's internals that the render-free step and the branch need.
        self._native = all(hasattr(env, name) for name in ("robot", "scene", "cid", "action_repeat", "get_state_obs"))

    # ------------------------------------------------------------------ steps
    def reset(self, state: Any) -> dict[str, Any]:
        """Reset to ``state`` (``robot_obs`` (15,), ``scene_obs`` (24,)) with its gripper command.

        calvin_env's ``Robot.reset`` restores the joints but not the last gripper command
        (``robot_obs[14]``): after a trial that ended closed, the next one would begin "closed"
        with an open gripper, and each trial's input would depend on how the previous one ended.
        """
        env = self.env
        obs = env.reset(robot_obs=np.asarray(state.robot_obs), scene_obs=np.asarray(state.scene_obs))
        robot = getattr(env, "robot", None)
        if robot is not None and hasattr(robot, "gripper_action"):
            wanted = 1 if float(state.robot_obs[14]) > 0 else -1
            if robot.gripper_action != wanted:
                robot.gripper_action = wanted
                obs = env.get_obs()
        return obs

    def step(self, action: Any, *, render: bool) -> tuple[dict[str, Any], dict[str, Any]]:
        """Execute one absolute action; ``(obs, info)``. Without ``render`` (and with calvin_env's
        internals) ``obs`` holds ``robot_obs`` and ``scene_obs`` only."""
        env = self.env
        if render or not self._native:
            obs, _, _, info = env.step(action)
            return obs, info
        # PlayTableSimEnv.step without get_obs's rendering (calvin_env 797142c, use_vr=False).
        env.robot.apply_action(action)
        for _ in range(env.action_repeat):
            env.p.stepSimulation(physicsClientId=env.cid)
        env.scene.step()
        return env.get_state_obs(), env.get_info()

    def render(self) -> dict[str, Any]:
        """The full observation (every camera of the env) of the current state."""
        return self.env.get_obs()

    def get_info(self) -> dict[str, Any]:
        return self.env.get_info()

    def scene(self) -> SceneState:
        if not self._native:
            raise NotImplementedError("this env has no calvin_env internals to read the scene from")
        return read_scene(self.env)

    @contextmanager
    def branch(self) -> Iterator[None]:
        """Step freely inside; the simulation is as before on exit."""
        if not self._native:
            raise NotImplementedError("this env has no calvin_env internals to branch")
        env = self.env
        p, cid = env.p, env.cid
        saved = p.saveState(physicsClientId=cid)
        python_state = _python_state(env)
        try:
            yield
        finally:
            p.restoreState(stateId=saved, physicsClientId=cid)
            p.removeState(saved, physicsClientId=cid)
            _restore_python_state(env, python_state)

    def close(self) -> None:
        close = getattr(self.env, "close", None)
        if callable(close):
            close()
            if getattr(self.env, "ownsPhysicsClient", False):
                # calvin_env's __del__ closes again and raises on the gone connection.
                self.env.ownsPhysicsClient = False


def _python_state(env: Any) -> dict[str, Any]:
    """calvin_env's state outside PyBullet: what its step and its task oracle read."""
    scene = env.scene
    return {
        "gripper_action": env.robot.gripper_action,
        "buttons": [(b.state, b.prev_is_pressed) for b in scene.buttons],
        "switches": [s.state for s in scene.switches],
        "lights": [light.state for light in scene.lights],
    }


def _restore_python_state(env: Any, state: dict[str, Any]) -> None:
    scene = env.scene
    env.robot.gripper_action = state["gripper_action"]
    for button, (logical, pressed) in zip(scene.buttons, state["buttons"]):
        button.state, button.prev_is_pressed = logical, pressed
    for switch, logical in zip(scene.switches, state["switches"]):
        switch.state = logical
    for light, logical in zip(scene.lights, state["lights"]):
        if light.state != logical:
            light.reset(logical.value)  # also its colour, which the cameras see


def as_sim(env: Any, static_camera: str = "static") -> Sim:
    """``env`` itself when it already is a :class:`Sim`, else :class:`CalvinSim` around it."""
    if all(callable(getattr(env, name, None)) for name in ("scene", "branch")) and hasattr(env, "camera"):
        return env
    return CalvinSim(env, static_camera)
