"""The llarva-rs simulator (a rapier Franka or Sawyer, eight RLBench-style tasks, a ray-cast
camera) as a ``gymnasium.Env``.

>>> import llarva
>>> env = llarva.sim.make("reach_target", control="end-effector keyframe")
>>> obs, info = env.reset(seed=0)
>>> obs["image"].shape, obs["state"].shape
((128, 128, 3), (7,))
>>> obs, reward, terminated, truncated, info = env.step(info["expert_action"])
"""

from __future__ import annotations

from typing import Any, Optional

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from . import _native

__all__ = ["LlarvaEnv", "make", "TASKS", "CONTROLS"]

#: The eight tasks, by the names the simulator and the ``llarva`` binary use.
TASKS = (
    "reach_target",
    "pick_and_lift",
    "push_buttons",
    "slide_block",
    "stack_blocks",
    "destack",
    "open_drawer",
    "put_in_drawer",
)

#: The control modes, as the instruction writes them.
CONTROLS = (
    "joint velocity",
    "delta joint position",
    "delta end-effector",
    "joint position",
    "end-effector keyframe",
)


def _image(obs: dict) -> np.ndarray:
    return np.frombuffer(obs["image"], dtype=np.uint8).reshape(obs["height"], obs["width"], 3)


def _depth(obs: dict) -> np.ndarray:
    return np.frombuffer(obs["depth"], dtype=np.float32).reshape(obs["height"], obs["width"])


class LlarvaEnv(gym.Env):
    """One task of the simulator. Observations are ``{"image": (H, W, 3) uint8, "depth": (H, W)
    float32 metres (inf where nothing is hit), "state": float64}``: the state is the joint positions in the joint modes, and the gripper's pose
    (x, y, z, roll, pitch, yaw) and its opening in keyframe control, as the instruction's
    history writes them. An action is the control mode's values with the gripper last (1
    open, 0 closed). The reward is 1 at success, which ends the episode; the action limit
    truncates it. ``info["expert_action"]`` is the scripted expert's next action from where
    the robot is, ``info["success"]`` whether the task holds.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        task: str = "reach_target",
        robot: str = "Franka",
        control: str = "end-effector keyframe",
        render_mode: Optional[str] = None,
    ) -> None:
        super().__init__()
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r} is not one of {self.metadata['render_modes']}")
        self.render_mode = render_mode
        self.task = task
        self._sim = _native.Sim(task, robot, control, True)
        low, high = self._sim.action_bounds
        self.action_space = spaces.Box(np.array(low), np.array(high), dtype=np.float64)
        probe = self._sim.reset(0)
        self.observation_space = spaces.Dict(
            {
                "image": spaces.Box(0, 255, (probe["height"], probe["width"], 3), dtype=np.uint8),
                "depth": spaces.Box(0.0, np.inf, (probe["height"], probe["width"]), dtype=np.float32),
                "state": spaces.Box(-np.inf, np.inf, (len(probe["state"]),), dtype=np.float64),
            }
        )
        self._last: Optional[dict] = None

    @property
    def action_limit(self) -> Optional[int]:
        """The actions an episode may take before it is truncated (keyframes in keyframe
        control)."""
        return self._sim.action_limit

    def _observation(self, obs: dict) -> dict:
        self._last = obs
        return {
            "image": _image(obs).copy(),
            "depth": _depth(obs).copy(),
            "state": np.asarray(obs["state"], dtype=np.float64),
        }

    def _info(self, obs: dict, success: bool) -> dict:
        expert = self._sim.expert_action()
        return {
            "expert_action": None if expert is None else np.asarray(expert, dtype=np.float64),
            "success": success,
            "step": obs["step"],
            "description": obs["description"],
        }

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None) -> tuple[dict, dict]:
        """A new scene: the one of ``seed``, else one drawn from the env's generator."""
        super().reset(seed=seed)
        scene = seed if seed is not None else int(self.np_random.integers(0, 2**31 - 1))
        obs = self._sim.reset(int(scene))
        return self._observation(obs), self._info(obs, False)

    def step(self, action: Any) -> tuple[dict, float, bool, bool, dict]:
        values = np.asarray(action, dtype=np.float64).reshape(-1)
        obs, success, done = self._sim.step([float(v) for v in values])
        return (
            self._observation(obs),
            1.0 if success else 0.0,
            bool(success),
            bool(done and not success),
            self._info(obs, success),
        )

    def render(self) -> Optional[np.ndarray]:
        """The last observation's camera frame (``render_mode="rgb_array"``)."""
        if self.render_mode is None or self._last is None:
            return None
        return _image(self._last).copy()


def make(
    task: str = "reach_target",
    robot: str = "Franka",
    control: str = "end-effector keyframe",
    seed: Optional[int] = None,
    render_mode: Optional[str] = None,
) -> LlarvaEnv:
    """The simulator on ``task`` (one of :data:`TASKS`) with ``robot`` ("Franka" or "Sawyer")
    in ``control`` (one of :data:`CONTROLS`); with ``seed``, the action space is seeded too."""
    env = LlarvaEnv(task, robot, control, render_mode)
    if seed is not None:
        env.action_space.seed(seed)
    return env


# `gymnasium.make("llarva/reach_target-v0", control="joint velocity")`, one id per task.
for _task in TASKS:
    _id = f"llarva/{_task}-v0"
    if _id not in gym.registry:
        gym.register(id=_id, entry_point="llarva.sim:LlarvaEnv", kwargs={"task": _task})
del _task, _id
