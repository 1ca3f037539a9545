"""HGAR-PushT-M-v0: PushT with the goal pose drawn per episode (UVA's multi-goal PushT)."""

from __future__ import annotations

import math

import numpy as np
from gymnasium import spaces

from hgar_env import pusht_geometry as geom
from hgar_env.pusht import TABLE, PushTEnv

GOAL_XY_RANGE = (156.0, 356.0)


class PushTMEnv(PushTEnv):
    """PushT with a randomised target T.

    ## Description
    ``HGAR-PushT-v0`` with the goal pose drawn at each reset from ``self.np_random``: x, y ~
    uniform(156, 356) px and angle ~ uniform(0, 2 pi). With the T reaching at most 121 px from its
    origin, every such goal lies wholly inside the walls. The goal is drawn in the image (as in UVA) and is
    also given as a pose, as an image of the target alone and as an instruction, so that a policy can be
    conditioned on an image or on language. The start state is drawn first, exactly as in PushT, so a seed
    gives both envs the same start; a goal that the start already satisfies is drawn again.

    ## Action Space
    As ``HGAR-PushT-v0``: ``Box(0, 512, (2,), float32)``, the agent's target position.

    ## Observation Space
    | obs_type | content |
    |---|---|
    | ``state`` | ``Box(8,) float64``: PushT's 5 numbers, then goal x, goal y (px), goal angle (rad, 0..2 pi) |
    | ``keypoints`` | ``Box(38,) float64``: PushT's 20 numbers, then the goal T's 9 keypoints |
    | ``pixels`` | ``Box(H, W, 3) uint8``, the goal T drawn in green |
    | ``pixels_agent_pos`` | ``Dict(pixels, agent_pos (2,), goal_state (3,), goal_pixels (H, W, 3))``; ``goal_pixels`` shows the T at the goal pose alone |

    ## Rewards
    As ``HGAR-PushT-v0``, against the episode's goal.

    ## Starting State
    As ``HGAR-PushT-v0``; then the goal. ``reset(options={"goal_pose": (x, y, angle)})`` sets the goal.

    ## Episode End
    As ``HGAR-PushT-v0``: success (coverage > threshold) terminates, 300 steps truncate.

    ## Arguments
    As ``HGAR-PushT-v0``.

    ## Version History
    - v0: initial release.

    ## Example
    >>> import gymnasium as gym, hgar_env
    >>> env = gym.make("HGAR-PushT-M-v0", obs_type="pixels_agent_pos")
    >>> obs, info = env.reset(seed=0)
    >>> info["instruction"]  # doctest: +SKIP
    'Push the gray T block onto the target at x=..., y=..., rotated ... degrees.'
    """

    def _make_observation_space(self) -> spaces.Space:
        base = super()._make_observation_space()
        goal_state = spaces.Box(np.zeros(3), np.array([TABLE, TABLE, 2 * math.pi]), dtype=np.float64)
        if self.obs_type == "state":
            return spaces.Box(
                np.concatenate([base.low, goal_state.low]),
                np.concatenate([base.high, goal_state.high]),
                dtype=np.float64,
            )
        if self.obs_type == "keypoints":  # the goal T lies inside the walls
            return spaces.Box(
                np.concatenate([base.low, np.zeros(18)]),
                np.concatenate([base.high, np.full(18, TABLE)]),
                dtype=np.float64,
            )
        if self.obs_type == "pixels":
            return base
        return spaces.Dict({**base.spaces, "goal_state": goal_state, "goal_pixels": base["pixels"]})

    def _reset_goal(self, options: dict) -> None:
        goal = options.get("goal_pose")
        if goal is not None:
            goal = np.asarray(goal, dtype=np.float64)
            if goal.shape != (3,) or not np.all(np.isfinite(goal)):
                raise ValueError(f"goal_pose must be 3 finite numbers (x, y, angle), got {options['goal_pose']!r}")
            self._set_goal(tuple(goal))
            return
        x, y = self._block.position
        block = (x, y, self._block.angle)
        while True:
            lo, hi = GOAL_XY_RANGE
            drawn = (self.np_random.uniform(lo, hi), self.np_random.uniform(lo, hi), self.np_random.uniform(0, 2 * math.pi))
            if geom.coverage(block, drawn) <= self.success_threshold:
                break
        self._set_goal(drawn)

    def _set_goal(self, goal: tuple[float, float, float]) -> None:
        x, y, a = (float(g) for g in goal)
        self.goal_pose = (x, y, a % (2 * math.pi))
        self.instruction = (
            f"Push the gray T block onto the target at x={x:.0f}, y={y:.0f}, "
            f"rotated {math.degrees(self.goal_pose[2]):.0f} degrees."
        )
        self._goal_pixels = None

    def _get_obs(self):
        obs = super()._get_obs()
        if self.obs_type == "state":
            return np.concatenate([obs, self.goal_pose])
        if self.obs_type == "keypoints":
            return np.concatenate([obs, np.array(geom.keypoints(self.goal_pose)).ravel()])
        if self.obs_type == "pixels":
            return obs
        if self._goal_pixels is None:
            self._goal_pixels = self.goal_image()
        obs["goal_state"] = np.array(self.goal_pose)
        obs["goal_pixels"] = self._goal_pixels.copy()
        return obs
