"""HGAR-AlohaTowel-v0: grasp the left edge of the towel and fold it over to the right (H-GAR Task 4)."""

from __future__ import annotations

import math

import numpy as np

from hgar_env.aloha import scene
from hgar_env.aloha.base import AlohaTask
from hgar_env.aloha.expert import Move, Pose, WaypointExpert, stay

COUNT = (3, 7)  # vertices along the towel's x (the edges' length) and y (the fold's direction)
SIZE = (0.12, 0.20)  # m
RADIUS = 0.003  # half the towel's thickness
CENTRE = (0.34, 0.0)
FOLD_MEAN, FOLD_MAX = 0.03, 0.05  # m: left edge over right edge, mean and worst vertex pair
STABLE_STEPS = 10


class AlohaTowelEnv(AlohaTask):
    """Grasp the left edge of the towel and move it to the right, folding it in half.

    ## Description
    The paper's fourth real-world task. A 12 x 20 cm towel lies flat in front of the arm, its left edge
    (in the top camera: the edge at the towel's +y) to be laid over its right edge. The towel is a MuJoCo
    flex: a 3 x 7 grid of vertices (7 along the fold's direction, which is where the cloth bends), 3 mm
    thick, inextensible edges, bending stiffness, self-collision, a terry towel's high friction (2).
    The fingers can only take it by pinching: pressed on the cloth and closed, they buckle a fold up
    between them. Flex elasticity needs MuJoCo's ``discrete`` integrator, which this task uses.

    Physics: 4 ms timesteps, 5 per control step (the rigid tasks take 2 ms x 10), and MuJoCo's sleeping
    of resting bodies (velocity tolerance 1e-4): a towel that lies still costs nothing until a finger
    touches it. The expert's success is unchanged by either (50 of 50 seeds).

    ## Action Space / Observation Space
    As every ALOHA task (``hgar_env.aloha.base``); ``environment_state`` holds the towel's 21 vertex
    positions (63 values, row by row: x index major).

    ## Stages and success
    1. ``edge_lifted``: the left edge's middle vertex is 3 cm above the table.
    2. ``towel_folded`` (after 1): each left-edge vertex lies over its right-edge partner (horizontal
       distance at most 5 cm, 3 cm on average, and higher), the gripper has let go (open and 3 cm above
       the left edge) and the towel rests (vertices slower than 5 cm/s), for 10 consecutive steps.
    Success: both stages.

    ## Rewards
    ``sparse``: the stage count. ``dense`` adds ``reach`` = 0.25 (1 - tanh(10 d)) for the gripper's
    distance to the left edge's middle and ``fold`` = 0.5 (1 - tanh(10 m)) for the mean distance m of
    the left edge to the right edge.

    ## Starting State
    The arm at ALOHA's start pose; the towel centred within 2 cm of (0.34, 0) m, turned by up to 0.15 rad.

    ## Episode End
    Terminated on success; truncated after 400 steps (8 s), or on a physics blow-up.

    ## Version History
    - v0: initial version.

    ``gym.make("HGAR-AlohaTowel-v0")``
    """

    instruction = "Grasp the left edge of the towel and move it to the right, folding it in half."
    stage_names = ("edge_lifted", "towel_folded")
    integrator = "discrete"
    timestep, substeps = 0.004, 5
    sleep_tolerance = 1e-4

    def _nominal_layout(self) -> dict:
        return {"towel_rgba": "0.25 0.55 0.8", "towel_x": CENTRE[0], "towel_y": CENTRE[1]}

    def _scene(self, lay: dict) -> tuple[str, str, str]:
        nx, ny = COUNT
        sx, sy = SIZE[0] / (nx - 1), SIZE[1] / (ny - 1)
        objects = f"""
    <flexcomp name="towel" type="grid" count="{nx} {ny} 1" spacing="{sx:.5f} {sy:.5f} {sx:.5f}"
              pos="{lay['towel_x']} {lay['towel_y']} {RADIUS}" radius="{RADIUS}" dim="2" mass="0.03"
              rgba="{lay['towel_rgba']} 1">
      <contact condim="3" selfcollide="auto" friction="2.0 0.005 0.0001"/>
      <edge equality="true"/>
      <elasticity young="2e4" poisson="0.2" thickness="{2 * RADIUS}" elastic2d="bend"/>
    </flexcomp>"""
        return objects, "", ""

    def _build(self) -> None:
        super()._build()
        m = self.model
        self._verts = m.flex_vertbodyid[m.flex_vertadr[0]: m.flex_vertadr[0] + m.flex_vertnum[0]]
        self._vqadr = np.array([m.jnt_qposadr[m.body_jntadr[b]] for b in self._verts])  # x, y, z slides follow
        self._rest = m.body_pos[self._verts].copy()  # (V, 3) at qpos = 0
        nx, ny = COUNT
        grid = np.arange(nx * ny).reshape(nx, ny)  # grid[i, j]: i along x, j along y
        self._left, self._right = grid[:, -1], grid[:, 0]

    @property
    def state_names(self) -> tuple[str, ...]:
        return tuple(f"towel_{i}_{c}" for i in range(COUNT[0] * COUNT[1]) for c in "xyz")

    def vertices(self) -> np.ndarray:
        """(V, 3) towel vertex positions, world frame."""
        return self.data.xpos[self._verts]

    def _environment_state(self) -> np.ndarray:
        return self.vertices().reshape(-1).copy()

    def _place(self, rng: np.random.Generator) -> None:
        dx, dy = rng.uniform(-0.02, 0.02, 2)
        yaw = rng.uniform(-0.15, 0.15)
        c, s = math.cos(yaw), math.sin(yaw)
        centre = np.array([self.layout["towel_x"], self.layout["towel_y"], 0.0])
        p = self._rest - centre
        moved = np.stack([c * p[:, 0] - s * p[:, 1], s * p[:, 0] + c * p[:, 1], p[:, 2]], axis=1) + centre
        moved[:, :2] += (dx, dy)
        for adr, d in zip(self._vqadr, moved - self._rest):
            self.data.qpos[adr: adr + 3] = d

    def _fold_error(self) -> tuple[float, float, bool]:
        v = self.vertices()
        left, right = v[self._left], v[self._right]
        dist = np.hypot(*(left[:, :2] - right[:, :2]).T)
        return float(dist.mean()), float(dist.max()), bool(np.all(left[:, 2] > right[:, 2] + 0.5 * RADIUS))

    def _folded_now(self) -> bool:
        if self.joint_value("left_finger") <= 0.04:  # still held: the cheap test first, as it runs every step
            return False
        v = self.vertices()
        if self.data.site("grip").xpos[2] <= v[self._left, 2].max() + 0.03:
            return False
        mean, worst, above = self._fold_error()
        resting = np.abs(self.data.qvel[self._vqadr[:, None] + np.arange(3)]).max() < 0.05
        return bool(mean <= FOLD_MEAN and worst <= FOLD_MAX and above and resting)

    def _after_step(self) -> None:
        folded = self._stages[0] and self._folded_now()  # a fold counts only once the edge was lifted
        self._task_state["stable"] = self._task_state.get("stable", 0) + 1 if folded else 0

    def _conditions(self) -> dict[str, bool]:
        mid = self._left[len(self._left) // 2]
        return {"edge_lifted": bool(self.vertices()[mid, 2] > 0.03),
                "towel_folded": self._task_state.get("stable", 0) >= STABLE_STEPS}

    def _dense_terms(self) -> dict[str, float]:
        if all(self._stages):
            return {"reach": 0.25, "fold": 0.5}
        mean, _, _ = self._fold_error()
        mid = self.vertices()[self._left[len(self._left) // 2]]
        d = float(np.linalg.norm(self.data.site("grip").xpos - mid))
        return {"reach": 0.25 * (1 - math.tanh(10 * d)), "fold": 0.5 * (1 - math.tanh(10 * mean))}

    def _extra_info(self) -> dict:
        v = self.vertices()
        return {"towel_left_edge": v[self._left].copy(), "towel_right_edge": v[self._right].copy()}


class TowelExpert(WaypointExpert):
    """Pinch the left edge's middle just inside the edge (pressed on the cloth, the closing fingers buckle
    a fold up between them), lift it, carry it over the right edge's middle, lower, let go, rise."""

    INSIDE = 0.012  # m inside the edge
    PINCH_Z = 0.029  # grip-site height of the pinch: the pads press 1 mm into the cloth
    RELEASE_Z = 0.045

    def __init__(self):
        super().__init__(self._plan)

    @classmethod
    def _plan(cls, info: dict) -> list[Move]:
        def frame(i):
            left, right = i["towel_left_edge"], i["towel_right_edge"]
            across = left.mean(0)[:2] - right.mean(0)[:2]  # right -> left, the fold's direction
            across /= np.linalg.norm(across)
            return left[len(left) // 2], right[len(right) // 2], across

        def yaw_of(across):
            return math.atan2(-across[0], across[1])  # the fingers open along the fold's direction

        def above_pinch(i, pose):
            mid, _, across = frame(i)
            xy = mid[:2] - cls.INSIDE * across
            return Pose(np.array([*xy, 0.10]), yaw_of(across))

        def pinch(i, pose):
            return Pose(np.array([pose.pos[0], pose.pos[1], cls.PINCH_Z]), pose.yaw)

        def up(height):
            return lambda i, pose: Pose(np.array([pose.pos[0], pose.pos[1], height]), pose.yaw)

        def over_right(i, pose):
            _, target, _ = frame(i)
            return Pose(np.array([target[0], target[1], 0.08]), pose.yaw)

        def lower(i, pose):
            return Pose(np.array([pose.pos[0], pose.pos[1], cls.RELEASE_Z]), pose.yaw)

        shut, open_ = scene.GRIPPER_RANGE
        return [Move(above_pinch, 40, gripper=0.045), Move(pinch, 30), Move(stay, 15, gripper=shut),
                Move(up(0.08), 30), Move(over_right, 50), Move(lower, 25), Move(stay, 25, gripper=open_),
                Move(up(cls.RELEASE_Z + 0.02), 20), Move(up(0.12), 25)]
