"""HGAR-AlohaDrawer-v0: open the drawer, place the toy into it, and then close it (H-GAR Task 2)."""

from __future__ import annotations

import math

import numpy as np

from hgar_env.aloha.base import AlohaTask
from hgar_env.aloha.expert import Move, Pose, WaypointExpert, pick_and_place, stay
from hgar_env.aloha.placement import SETTLED_SPEED, TOY_KINDS, rgba, toy_grasp, toy_xml

DEPTH, HALF_W, HEIGHT = 0.17, 0.1, 0.10  # cabinet, m; its open front faces the arm (-x)
TRAVEL = 0.13  # the drawer's slide range is [-TRAVEL, 0]; negative = open
FLOOR_TOP = 0.016  # the drawer's floor
INNER = (0.156, 0.08, 0.045)  # drawer interior: depth from the front panel, half width, wall height
BAR_OFFSET = 0.055  # the handle bar's centre, in front of the cabinet's face
BAR_Z = 0.06
OPEN_AT, CLOSED_AT = -0.09, -0.012


class AlohaDrawerEnv(AlohaTask):
    """Open the drawer, place the toy into the drawer, and then close it.

    ## Description
    The paper's second real-world task: a cabinet (17 x 20 x 10 cm) with one drawer on a slide joint
    (13 cm of travel) and a handle bar in front; a toy (a duck by default) lies beside it.

    ## Action Space / Observation Space
    As every ALOHA task (``hgar_env.aloha.base``); ``environment_state`` holds the toy's pose and the
    drawer's slide position (8 values).

    ## Stages and success
    1. ``drawer_open``: the slide is open by at least 9 cm.
    2. ``toy_in_drawer`` (after 1): the toy's centre lies inside the drawer's interior (in the drawer's
       frame, 1 cm from its walls, below the walls' top) and it rests (slower than 5 cm/s).
    3. ``drawer_closed`` (after 2): the slide is within 1.2 cm of closed, with the toy still inside.
    Success: the three stages done.

    ## Rewards
    ``sparse``: the stage count. ``dense`` adds ``reach`` = 0.25 (1 - tanh(10 d)) for the gripper's
    distance to the current stage's handle (the bar, the toy, the bar) and ``progress`` in [0, 0.5]: the
    share of the slide's travel done for stages 1 and 3, 0.5 (1 - tanh(10 d)) of the toy's distance to
    the drawer's centre for stage 2.

    ## Starting State
    The arm at ALOHA's start pose, the drawer closed. The cabinet centred at (0.47, -0.08) m, the toy
    within 2.5 cm of (0.27, 0.12) with a random heading. ``randomize=True`` (the augmented task) draws the
    cabinet's and toy's colours and positions and the toy's kind and size.

    ## Episode End
    Terminated on success; truncated after 700 steps (14 s), or on a physics blow-up.

    ## Version History
    - v0: initial version.

    ``gym.make("HGAR-AlohaDrawer-v0")``
    """

    instruction = "Open the drawer, place the toy into the drawer, and then close it."
    stage_names = ("drawer_open", "toy_in_drawer", "drawer_closed")
    state_bodies = ("toy",)
    state_joints = ("drawer_slide",)
    randomizable = True

    def _nominal_layout(self) -> dict:
        return {"cabinet_x": 0.47, "cabinet_y": -0.08, "cabinet_rgba": "0.55 0.38 0.22",
                "drawer_rgba": "0.8 0.65 0.45", "toy_kind": "duck", "toy_half": 0.021, "toy_rgba": "0.95 0.85 0.1",
                "toy_x": 0.27, "toy_y": 0.12, "jitter": 0.025}

    def _random_layout(self, rng: np.random.Generator) -> dict:
        def colour():
            return " ".join(f"{v:.3f}" for v in rng.uniform(0.1, 0.95, 3))

        return {"cabinet_x": float(rng.uniform(0.45, 0.50)), "cabinet_y": float(rng.uniform(-0.12, -0.04)),
                "cabinet_rgba": colour(), "drawer_rgba": colour(), "toy_kind": str(rng.choice(TOY_KINDS)),
                "toy_half": float(rng.uniform(0.018, 0.023)), "toy_rgba": colour(),
                "toy_x": float(rng.uniform(0.24, 0.30)), "toy_y": float(rng.uniform(0.08, 0.15)), "jitter": 0.015}

    def _scene(self, lay: dict) -> tuple[str, str, str]:
        cab, drw = rgba(lay["cabinet_rgba"]), rgba(lay["drawer_rgba"])
        f = -DEPTH / 2  # the cabinet's front face, in its frame
        d_in, w_in, h_in = INNER
        wall_z = FLOOR_TOP + h_in / 2
        objects = f"""
    <body name="cabinet" pos="{lay['cabinet_x']} {lay['cabinet_y']} 0">
      <geom type="box" size="{DEPTH / 2} {HALF_W} 0.005" pos="0 0 0.005" rgba="{cab}"/>
      <geom type="box" size="{DEPTH / 2} {HALF_W} 0.005" pos="0 0 {HEIGHT - 0.005}" rgba="{cab}"/>
      <geom type="box" size="{DEPTH / 2} 0.005 {HEIGHT / 2}" pos="0 {HALF_W - 0.005} {HEIGHT / 2}" rgba="{cab}"/>
      <geom type="box" size="{DEPTH / 2} 0.005 {HEIGHT / 2}" pos="0 {-(HALF_W - 0.005)} {HEIGHT / 2}" rgba="{cab}"/>
      <geom type="box" size="0.005 {HALF_W} {HEIGHT / 2}" pos="{DEPTH / 2 - 0.005} 0 {HEIGHT / 2}" rgba="{cab}"/>
    </body>
    <body name="drawer" pos="{lay['cabinet_x']} {lay['cabinet_y']} 0">
      <joint name="drawer_slide" type="slide" axis="1 0 0" range="{-TRAVEL} 0" damping="3" frictionloss="0.2"
             armature="0.05"/>
      <geom type="box" size="{d_in / 2} {w_in + 0.006} 0.003" pos="{f + d_in / 2} 0 {FLOOR_TOP - 0.003}" rgba="{drw}"
            mass="0.2"/>
      <geom name="drawer_front" type="box" size="0.005 {HALF_W - 0.004} 0.038" pos="{f - 0.005} 0 {0.012 + 0.038}"
            rgba="{drw}" mass="0.1"/>
      <geom type="box" size="0.003 {w_in + 0.006} {h_in / 2}" pos="{f + d_in + 0.003} 0 {wall_z}" rgba="{drw}"
            mass="0.05"/>
      <geom type="box" size="{d_in / 2} 0.003 {h_in / 2}" pos="{f + d_in / 2} {w_in + 0.003} {wall_z}" rgba="{drw}"
            mass="0.05"/>
      <geom type="box" size="{d_in / 2} 0.003 {h_in / 2}" pos="{f + d_in / 2} {-(w_in + 0.003)} {wall_z}"
            rgba="{drw}" mass="0.05"/>
      <geom name="handle" type="box" size="0.004 0.04 0.004" pos="{f - BAR_OFFSET} 0 {BAR_Z}"
            rgba="0.75 0.75 0.78 1" mass="0.02"/>
      <geom type="box" size="{(BAR_OFFSET - 0.014) / 2} 0.004 0.004" pos="{f - 0.01 - (BAR_OFFSET - 0.014) / 2} 0.036 {BAR_Z}"
            rgba="0.75 0.75 0.78 1" mass="0.01"/>
      <geom type="box" size="{(BAR_OFFSET - 0.014) / 2} 0.004 0.004" pos="{f - 0.01 - (BAR_OFFSET - 0.014) / 2} -0.036 {BAR_Z}"
            rgba="0.75 0.75 0.78 1" mass="0.01"/>
    </body>
    <body name="toy" pos="{lay['toy_x']} {lay['toy_y']} {lay['toy_half']}">
      <freejoint name="toy_joint"/>
      {toy_xml(lay['toy_kind'], lay['toy_half'], lay['toy_rgba'])}
    </body>"""
        extra = '<contact><exclude body1="cabinet" body2="drawer"/></contact>'  # the slide joint guides it
        return objects, "", extra

    def _place(self, rng: np.random.Generator) -> None:
        lay = self.layout
        dx, dy = rng.uniform(-lay["jitter"], lay["jitter"], 2)
        yaw = rng.uniform(-0.6, 0.6)
        self.data.joint("toy_joint").qpos[:] = [lay["toy_x"] + dx, lay["toy_y"] + dy, lay["toy_half"],
                                                math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]

    def _toy_in_drawer(self) -> bool:
        lay = self.layout
        slide = self.joint_value("drawer_slide")
        p = self.data.body("toy").xpos
        lx = p[0] - (lay["cabinet_x"] - DEPTH / 2 + slide)  # from the drawer's front inner face
        ly = p[1] - lay["cabinet_y"]
        inside = 0.01 < lx < INNER[0] - 0.01 and abs(ly) < INNER[1] - 0.01 and p[2] < FLOOR_TOP + INNER[2]
        slow = np.linalg.norm(self.data.joint("toy_joint").qvel[:3]) < SETTLED_SPEED
        return bool(inside and slow)

    def _conditions(self) -> dict[str, bool]:
        slide = self.joint_value("drawer_slide")
        inside = self._toy_in_drawer()
        return {"drawer_open": slide <= OPEN_AT, "toy_in_drawer": inside,
                "drawer_closed": slide >= CLOSED_AT and inside}

    def _dense_terms(self) -> dict[str, float]:
        stage = sum(self._stages)
        if stage == 3:
            return {"reach": 0.25, "progress": 0.5}
        grip = self.data.site("grip").xpos
        slide = self.joint_value("drawer_slide")
        if stage == 1:
            p = self.data.body("toy").xpos
            centre = np.array([self.layout["cabinet_x"] - DEPTH / 2 + slide + INNER[0] / 2, self.layout["cabinet_y"]])
            progress = 0.5 * (1 - math.tanh(10 * float(np.hypot(*(p[:2] - centre)))))
        else:
            p = self.data.geom("handle").xpos
            progress = 0.5 * min(1.0, (-slide if stage == 0 else TRAVEL + slide) / TRAVEL)
        return {"reach": 0.25 * (1 - math.tanh(10 * float(np.linalg.norm(grip - p)))), "progress": progress}


class DrawerExpert(WaypointExpert):
    """Hook the closed fingers behind the handle bar and pull; pick the toy and drop it into the open
    drawer; push the bar back until the drawer closes."""

    def __init__(self):
        super().__init__(self._plan)

    @staticmethod
    def _plan(info: dict) -> list[Move]:
        lay = info["layout"]
        closed_q = 0.021
        front = lay["cabinet_x"] - DEPTH / 2  # the cabinet's face

        def slide(i):
            return i["joints"]["drawer_slide"]

        def hook_above(i, pose):  # over the gap between the bar and the drawer's front panel
            x = front + slide(i) - 0.01 - (BAR_OFFSET - 0.014) / 2
            return Pose(np.array([x, lay["cabinet_y"], BAR_Z + 0.09]), 0.0)

        def down_to_bar(i, pose):
            return Pose(np.array([pose.pos[0], pose.pos[1], BAR_Z + 0.004]), 0.0)

        def pull(i, pose):
            return Pose(pose.pos + np.array([-0.122, 0, 0]), 0.0)

        def up(i, pose):
            return Pose(pose.pos + np.array([0, 0, 0.09]), pose.yaw)

        def drop_point(i):
            s = slide(i)  # the drawer's exposed part lies between its front panel and the cabinet's face
            return np.array([front + s / 2 + 0.004, lay["cabinet_y"], FLOOR_TOP])

        def behind_bar(i, pose):  # on the arm's side of the bar, clear of it
            x = front + slide(i) - BAR_OFFSET - 0.004 - 0.014 - 0.016
            return Pose(np.array([x, lay["cabinet_y"], BAR_Z + 0.09]), 0.0)

        def push(i, pose):
            x = front - BAR_OFFSET - 0.004 - 0.014 + 0.004  # the pad's face a little past the closed bar
            return Pose(np.array([x, pose.pos[1], pose.pos[2]]), 0.0)

        return ([Move(hook_above, 45, gripper=closed_q), Move(down_to_bar, 25), Move(pull, 60), Move(up, 20)]
                + pick_and_place("toy", "toy_half", drop_point, *toy_grasp(lay), release_height=0.012)
                + [Move(behind_bar, 40, gripper=closed_q), Move(down_to_bar, 25), Move(push, 60), Move(stay, 10),
                   Move(up, 20)])
