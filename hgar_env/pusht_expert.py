"""Scripted expert for PushT and PushT-M: push primitives chosen by simulating each one.

The expert reads the simulator state from ``info`` (agent position and velocity, block and goal pose),
so it drives any env of the PushT family through ``act(info)``. At each decision it builds candidate
pushes, one per contact point on the T's outline and push length: travel around the T to a point just
outside the contact, then push along the edge's inward normal. Each candidate is rolled out in a private
copy of the env started from the current state; the one that ends closest to the goal (mean keypoint
distance, plus a price per step; a success wins outright, the quicker the better) is executed open loop,
then the expert plans again.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from hgar_env import pusht_geometry as geom
from hgar_env.pusht_m import PushTMEnv

AGENT_RADIUS = 15.0
# The T's outline, counter-clockwise in the body frame: (start, end, outward normal) of each edge.
OUTLINE = (
    ((-60.0, 0.0), (60.0, 0.0), (0.0, -1.0)),
    ((60.0, 0.0), (60.0, 30.0), (1.0, 0.0)),
    ((60.0, 30.0), (30.0, 30.0), (0.0, 1.0)),  # bar top, right of the stem (a disc touches it up to u = 30)
    ((15.0, 30.0), (15.0, 120.0), (1.0, 0.0)),
    ((15.0, 120.0), (-15.0, 120.0), (0.0, 1.0)),
    ((-15.0, 120.0), (-15.0, 30.0), (-1.0, 0.0)),
    ((-30.0, 30.0), (-60.0, 30.0), (0.0, 1.0)),
    ((-60.0, 30.0), (-60.0, 0.0), (-1.0, 0.0)),
)
DETOUR_RADIUS = 118.0  # px from the T's CoG: the agent's path around the T keeps clear of it
TRAVEL_SPEED = 50.0  # px per env step of the commanded target while travelling
PUSH_SPEED = 18.0  # px per env step while pushing
STEP_PRICE = 0.04  # fraction of the remaining keypoint error that a step must win to be worth taking


def _t_distance(u: float, v: float) -> float:
    """Distance from a body-frame point to the T (0 inside)."""
    best = math.inf
    for u0, u1, v0, v1 in geom.T_BOXES:
        du = max(u0 - u, 0.0, u - u1)
        dv = max(v0 - v, 0.0, v - v1)
        best = min(best, math.hypot(du, dv))
    return best


def _keypoint_error(block, goal) -> float:
    a, b = geom.keypoints(block), geom.keypoints(goal)
    return sum(math.hypot(p[0] - q[0], p[1] - q[1]) for p, q in zip(a, b)) / len(a)


class PushTExpert:
    """``reset()`` at each episode start, then ``act(info)`` -> action (float32 (2,))."""

    def __init__(self, success_threshold: float = 0.95):
        self.success_threshold = success_threshold
        # a private env to try candidates in; PushT-M's, as it takes the goal as a reset option
        self._sim = PushTMEnv(obs_type="state", success_threshold=success_threshold)
        self._plan: deque = deque()

    def reset(self) -> None:
        self._plan.clear()

    def act(self, info: dict) -> np.ndarray:
        if not self._plan:
            self._plan.extend(self._best_plan(info))
        return np.asarray(self._plan.popleft(), dtype=np.float32)

    # -- planning -------------------------------------------------------------------------------------
    def _best_plan(self, info: dict) -> list[tuple[float, float]]:
        agent, block, goal = tuple(info["agent_pos"]), tuple(info["block_pose"]), tuple(info["goal_pose"])
        start = {"reset_to_state": [*agent, *block], "agent_vel": tuple(info["agent_vel"]), "goal_pose": goal}
        error = _keypoint_error(block, goal)
        lengths = tuple(max(1.5, min(f * error, 80.0)) for f in (0.3, 0.7, 1.5))
        best_cost, best_plan = math.inf, None
        for plan in self._candidates(agent, block, lengths):
            cost = self._rollout(start, plan)
            if cost < best_cost:
                best_cost, best_plan = cost, plan
        return best_plan

    def _rollout(self, start: dict, plan) -> float:
        """Cost of a plan from ``start``: keypoint error at its end, priced per step; a success wins."""
        self._sim.reset(options=start)
        for k, action in enumerate(plan):
            _, _, terminated, _, info = self._sim.step(action)
            if terminated:
                return -1000.0 + k
        error = _keypoint_error(tuple(info["block_pose"]), tuple(info["goal_pose"]))
        return error * (1.0 + STEP_PRICE * len(plan))

    def _candidates(self, agent, block, lengths):
        x, y, a = block
        c, s = math.cos(a), math.sin(a)
        cog = geom.to_world(block, (geom.COG,))[0]
        for (u0, v0), (u1, v1), (nu, nv) in OUTLINE:
            edge_len = math.hypot(u1 - u0, v1 - v0)
            fractions = (0.2, 0.5, 0.8) if edge_len > 40 else (0.5,)
            for f in fractions:
                u, v = u0 + f * (u1 - u0), v0 + f * (v1 - v0)
                p = (x + c * u - s * v, y + s * u + c * v)  # contact point, world
                n = (c * nu - s * nv, s * nu + c * nv)  # outward normal, world
                ready = (p[0] + n[0] * (AGENT_RADIUS + 12.0), p[1] + n[1] * (AGENT_RADIUS + 12.0))
                travel = self._travel(agent, ready, block, cog)
                if travel is None:
                    continue
                for length in lengths:
                    speed = min(PUSH_SPEED, max(2.0, length / 2.0))
                    push = _ramp(ready, (-n[0], -n[1]), 12.0 + length, speed)
                    yield travel + push + push[-1:] * 2  # hold: let the agent finish the push

    def _travel(self, agent, target, block, cog):
        """Targets that bring the agent from ``agent`` to ``target`` without touching the T."""
        if not all(0.0 <= t <= 512.0 for t in target):
            return None
        waypoints = [agent]
        if not self._clear(agent, target, block):
            # go around the T's CoG on a circle, in the shorter direction
            b0 = math.atan2(agent[1] - cog[1], agent[0] - cog[0])
            b1 = math.atan2(target[1] - cog[1], target[0] - cog[0])
            turn = (b1 - b0 + math.pi) % (2 * math.pi) - math.pi
            r0 = max(DETOUR_RADIUS, math.hypot(agent[0] - cog[0], agent[1] - cog[1]))
            n_arc = max(1, int(abs(turn) / (math.pi / 6)) + 1)
            for i in range(n_arc + 1):
                b = b0 + turn * i / n_arc
                r = DETOUR_RADIUS if i else r0
                wp = (min(max(cog[0] + r * math.cos(b), 10.0), 502.0), min(max(cog[1] + r * math.sin(b), 10.0), 502.0))
                waypoints.append(wp)
        waypoints.append(target)
        targets = []
        for p, q in zip(waypoints, waypoints[1:]):
            targets.extend(_ramp(p, None, 0.0, TRAVEL_SPEED, end=q)[1:])
        targets.append(target)  # one more step to settle
        return targets

    @staticmethod
    def _clear(p, q, block) -> bool:
        """Whether the straight move p -> q keeps the agent off the T (4 px of margin)."""
        x, y, a = block
        c, s = math.cos(a), math.sin(a)
        n = max(2, int(math.hypot(q[0] - p[0], q[1] - p[1]) / 8.0))
        for i in range(n + 1):
            t = i / n
            wx, wy = p[0] + t * (q[0] - p[0]) - x, p[1] + t * (q[1] - p[1]) - y
            u, v = c * wx + s * wy, -s * wx + c * wy
            if _t_distance(u, v) < AGENT_RADIUS + 4.0:
                return False
        return True


def _ramp(start, direction, length: float, speed: float, end=None) -> list[tuple[float, float]]:
    """Targets moving from ``start`` at ``speed`` px/step along ``direction`` for ``length`` (or to ``end``)."""
    if end is not None:
        dx, dy = end[0] - start[0], end[1] - start[1]
        length = math.hypot(dx, dy)
        direction = (dx / length, dy / length) if length > 0 else (0.0, 0.0)
    n = max(1, math.ceil(length / speed))
    return [
        (min(max(start[0] + direction[0] * length * i / n, 0.0), 512.0),
         min(max(start[1] + direction[1] * length * i / n, 0.0), 512.0))
        for i in range(n + 1)
    ]
