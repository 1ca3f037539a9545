"""The scripted experts of the ALOHA tasks: Cartesian moves of the gripper solved to joint targets.

A task's plan is a list of ``Move``s. Each move's target (grip-site position, the heading and pitch of
the approach axis, the finger target) is computed from ``info`` when the move starts, so the plan
follows where the objects really are. The executor interpolates from the last commanded pose to the
target along a straight line with a smooth (cubic) time profile, solves each point with the
project's damped-least-squares IK (``hgar_env.aloha.ik``) warm-started from the previous solution, and
emits the joints as the env's action: a recorded demonstration replays exactly.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Callable

import numpy as np

from hgar_env.aloha.ik import ArmIK, pitched

DOWN = math.pi / 2  # pitch of a top-down approach


@dataclass
class Pose:
    pos: np.ndarray  # (3,) m, the grip site
    yaw: float  # heading of the approach axis (and of the wrist for a top-down grasp), rad
    pitch: float = DOWN  # below the horizontal, rad


@dataclass
class Move:
    target: Callable[[dict, Pose], Pose]  # (info at the move's start, the current pose) -> the goal pose
    steps: int  # control steps the move takes
    gripper: float | None = None  # finger target reached at the move's end; None keeps it


def stay(info: dict, pose: Pose) -> Pose:
    return pose


def grasp_yaw(object_yaw: float, pos: np.ndarray, symmetry: float) -> float:
    """The gripper heading that closes the fingers across an object of heading ``object_yaw`` (fingers
    open along the object's y axis), among its ``symmetry``-periodic equivalents the one nearest the
    radial direction from the arm's base (the wrist's natural heading)."""
    radial = math.atan2(pos[1], pos[0])
    k = round((radial - object_yaw) / symmetry)
    return object_yaw + k * symmetry


class WaypointExpert:
    """``reset()`` per episode, then ``act(info) -> action`` (7,). ``plan(info) -> [Move, ...]`` is called
    at the first step of each episode."""

    def __init__(self, plan: Callable[[dict], list[Move]]):
        self.plan = plan
        self.ik = ArmIK()
        self.reset()

    def reset(self) -> None:
        self._moves: deque | None = None
        self._current = None

    def act(self, info: dict) -> np.ndarray:
        if self._moves is None:
            self._q = np.array(info["agent_pos"][:6], dtype=np.float64)
            self._grip = float(info["agent_pos"][6])
            pos, rot = self.ik.forward(self._q)
            x = rot[:, 0]
            self._pose = Pose(pos, math.atan2(x[1], x[0]), math.asin(float(np.clip(-x[2], -1, 1))))
            self._moves = deque(self.plan(info))
        if self._current is None and self._moves:
            move = self._moves.popleft()
            goal = move.target(info, self._pose)
            self._current = (move, self._pose, goal, self._grip, 0)
        grip = self._grip
        if self._current is not None:
            move, start, goal, grip0, k = self._current
            k += 1
            s = k / move.steps
            s = s * s * (3 - 2 * s)
            pos = start.pos + s * (goal.pos - start.pos)
            yaw = start.yaw + s * _angle_diff(goal.yaw, start.yaw)
            pitch = start.pitch + s * (goal.pitch - start.pitch)
            self._q, _ = self.ik.solve(pos, pitched(yaw, pitch), self._q)
            grip = grip0 if move.gripper is None else grip0 + s * (move.gripper - grip0)
            if k >= move.steps:
                self._pose, self._grip, self._current = goal, grip, None
            else:
                self._current = (move, start, goal, grip0, k)
        return np.append(self._q, grip).astype(np.float32)


def _angle_diff(a: float, b: float) -> float:
    return (a - b + math.pi) % (2 * math.pi) - math.pi


PAD_HALF_LENGTH = 0.025  # the finger pads reach this far below the grip site
TABLE_CLEARANCE = 0.004


def pick_and_place(obj: str, size_key: str, place: Callable[[dict], np.ndarray], symmetry: float,
                   grip_closed: float, hover: float = 0.10, lift: float = 0.12,
                   release_height: float = 0.008) -> list[Move]:
    """Top-down pick of body ``obj`` (its half height is ``info["layout"][size_key]``) and release with its
    bottom ``release_height`` above the surface point ``place(info)`` (x, y, z)."""
    from hgar_env.aloha.base import yaw_of

    held = {"offset": 0.0}  # grip-site height above the object's centre, fixed at the grasp

    def above_obj(info, pose):
        p = info["objects"][obj]
        yaw = grasp_yaw(yaw_of(p[3:]), p[:3], symmetry)
        return Pose(np.array([p[0], p[1], p[2] + hover]), yaw)

    def at_obj(info, pose):
        p = info["objects"][obj]
        z = max(p[2], PAD_HALF_LENGTH + TABLE_CLEARANCE)  # the pads stop short of the table
        held["offset"] = z - p[2]
        return Pose(np.array([p[0], p[1], z]), pose.yaw)

    def up(info, pose):
        return Pose(pose.pos + np.array([0, 0, lift]), pose.yaw)

    def above_place(info, pose):
        target = place(info)
        return Pose(np.array([target[0], target[1], target[2] + lift]), pose.yaw)

    def lower(info, pose):
        target = place(info)
        half = info["layout"][size_key]
        return Pose(np.array([target[0], target[1], target[2] + half + release_height + held["offset"]]), pose.yaw)

    open_ = 0.045
    return [
        Move(above_obj, 40, gripper=open_),
        Move(at_obj, 25),
        Move(stay, 12, gripper=grip_closed),
        Move(up, 25),
        Move(above_place, 40),
        Move(lower, 25),
        Move(stay, 10, gripper=open_),
        Move(up, 20),
    ]
