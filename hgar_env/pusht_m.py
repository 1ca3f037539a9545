"""HGAR-PushT-M-v0: PushT with the goal pose drawn per episode (UVA's multi-goal PushT)."""

from __future__ import annotations

import math

import numpy as np
from gymnasium import spaces

from hgar_env import pusht_geometry as geom
from hgar_env.errors import UserError
from hgar_env.pusht import GOAL_POSE, TABLE, PushTEnv

GOAL_XY_RANGE = (156.0, 356.0)
FRAMES = ("table", "goal")
# in the goal frame, points lie within these bounds: |p - goal| <= sqrt(2) (356 - 0) for agent targets, and
# sqrt(2) (512 + 121 - 156) for T keypoints (the T may hang 121 px over a wall), around PushT's goal centre
_ACTION_REACH = math.sqrt(2) * GOAL_XY_RANGE[1]
_POINT_REACH = math.sqrt(2) * (TABLE + geom.KEYPOINT_REACH - GOAL_XY_RANGE[0])


def _rigid(points, angle, before, after) -> np.ndarray:
    """rotate (points - before) by angle, then add after; (..., 2) each, angle (...)."""
    d = points - before
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c * d[..., 0] - s * d[..., 1], s * d[..., 0] + c * d[..., 1]], axis=-1) + after


def to_goal_frame(points, goal_pose) -> np.ndarray:
    """Table points (..., 2) -> the goal frame of ``goal_pose`` ((3,), or (..., 3), one per point): the
    rigid map that takes the episode's goal T onto PushT's fixed goal (``hgar_env.pusht.GOAL_POSE``), so
    that a PushT-M observation reads as a PushT one with the walls moved."""
    p = np.asarray(points, np.float64)
    g = np.broadcast_to(np.asarray(goal_pose, np.float64), (*p.shape[:-1], 3))
    return _rigid(p, GOAL_POSE[2] - g[..., 2], g[..., :2], np.asarray(GOAL_POSE[:2]))


def from_goal_frame(points, goal_pose) -> np.ndarray:
    """The inverse of ``to_goal_frame``: goal-frame points (..., 2) -> table points."""
    p = np.asarray(points, np.float64)
    g = np.broadcast_to(np.asarray(goal_pose, np.float64), (*p.shape[:-1], 3))
    return _rigid(p, g[..., 2] - GOAL_POSE[2], np.asarray(GOAL_POSE[:2]), g[..., :2])


def keypoints_in_goal_frame(obs, goal_pose) -> np.ndarray:
    """A ``keypoints`` observation in the table frame (..., 38), or PushT's first 20 numbers of it -> the
    goal frame (..., 38): the T's 9 keypoints and the agent mapped by ``to_goal_frame``, then PushT's goal
    T's 9 keypoints (a constant) in place of the episode's."""
    obs = np.asarray(obs, np.float64)
    points = obs[..., :20].reshape(*obs.shape[:-1], 10, 2)
    mapped = to_goal_frame(points, np.asarray(goal_pose, np.float64)[..., None, :])  # one goal for all 10 points
    fixed = np.broadcast_to(np.array(geom.keypoints(GOAL_POSE)).ravel(), (*obs.shape[:-1], 18))
    return np.concatenate([mapped.reshape(*obs.shape[:-1], 20), fixed], axis=-1)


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
    As ``HGAR-PushT-v0``, and ``frame``: ``"table"`` (default) or ``"goal"``. In the goal frame the
    low-dim observations (``state``, ``keypoints``) and the actions are taken through the rigid map that
    puts the episode's goal T onto PushT's goal pose (``to_goal_frame``): the goal part of the observation
    is then a constant, the block and agent are seen relative to the goal, and an action is a target in
    that frame (mapped back to the table, then clipped to it). ``info`` (poses, coverage) and the images
    stay in the table frame; the experts act in the table frame. The action space widens to
    ``Box(-248, 760, (2,))``, the goal frame's image of the table.

    ## Version History
    - v0: initial release.

    ## Example
    >>> import gymnasium as gym, hgar_env
    >>> env = gym.make("HGAR-PushT-M-v0", obs_type="pixels_agent_pos")
    >>> obs, info = env.reset(seed=0)
    >>> info["instruction"]  # doctest: +SKIP
    'Push the gray T block onto the target at x=..., y=..., rotated ... degrees.'
    """

    def __init__(self, obs_type: str = "state", frame: str = "table", **kwargs):
        if frame not in FRAMES:
            raise UserError(f"unknown frame {frame!r}; valid: {', '.join(FRAMES)}")
        if frame == "goal" and obs_type not in ("state", "keypoints"):
            raise UserError(f"frame='goal' maps the low-dim observations (state, keypoints); obs_type {obs_type!r} "
                            "holds images, which stay in the table frame")
        self.frame = frame
        super().__init__(obs_type=obs_type, **kwargs)
        if frame == "goal":
            c = GOAL_POSE[0]  # = GOAL_POSE[1]
            self.action_space = spaces.Box(c - _ACTION_REACH, c + _ACTION_REACH, shape=(2,), dtype=np.float32)

    def step(self, action):
        act = np.asarray(action, dtype=np.float64)
        if self.frame == "goal" and act.shape == (2,):  # PushT's step checks the shape and finiteness
            action = from_goal_frame(act, self.goal_pose)
        return super().step(action)

    def _make_observation_space(self) -> spaces.Space:
        if self.frame == "goal":
            return self._goal_frame_space()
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
                raise UserError(f"goal_pose must be 3 finite numbers (x, y, angle), got {options['goal_pose']!r}")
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

    def _goal_frame_space(self) -> spaces.Box:
        """The goal frame's bounds: block and agent within the frame's image of the table; the goal part
        (PushT's goal, a constant) within the table frame's own bounds."""
        lo, hi = GOAL_POSE[0] - _POINT_REACH, GOAL_POSE[0] + _POINT_REACH
        if self.obs_type == "state":
            return spaces.Box(np.array([lo] * 4 + [0.0] * 4), np.array([hi] * 4 + [2 * math.pi, TABLE, TABLE, 2 * math.pi]),
                              dtype=np.float64)
        return spaces.Box(np.concatenate([np.full(20, lo), np.zeros(18)]), np.concatenate([np.full(20, hi), np.full(18, TABLE)]),
                          dtype=np.float64)

    def _get_obs(self):
        obs = super()._get_obs()
        if self.frame == "goal":
            if self.obs_type == "keypoints":
                return keypoints_in_goal_frame(obs, self.goal_pose)
            agent, block = to_goal_frame(obs[:2], self.goal_pose), to_goal_frame(obs[2:4], self.goal_pose)
            angle = (obs[4] + GOAL_POSE[2] - self.goal_pose[2]) % (2 * math.pi)
            return np.array([*agent, *block, angle, *GOAL_POSE], dtype=np.float64)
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
