"""HGAR-AlohaMouse-v0: pick up the mouse and place it on the mouse pad (H-GAR Task 3)."""

from __future__ import annotations

import math

import numpy as np

from hgar_env.aloha import scene
from hgar_env.aloha.base import AlohaTask
from hgar_env.aloha.expert import Move, WaypointExpert, pick_and_place
from hgar_env.aloha.placement import SETTLED_SPEED, grip_target

PAD_HALF = (0.1, 0.08, 0.0015)  # m
MOUSE_HALF = (0.032, 0.02, 0.012)  # length, width, height
STABLE_STEPS = 10  # the mouse must rest on the pad, released, this many consecutive steps


class AlohaMouseEnv(AlohaTask):
    """Pick up the mouse and place it on the mouse pad.

    ## Description
    The paper's third real-world task: a computer mouse (6.4 x 4 x 2.4 cm: straight sides under a dome) lies
    on the table; the arm must lift it and leave it on a thin mouse pad (20 x 16 cm).

    ## Action Space / Observation Space
    As every ALOHA task (``hgar_env.aloha.base``); ``environment_state`` holds the mouse's pose (7).

    ## Stages and success
    One stage, ``mouse_on_pad``: all four corners of the mouse's footprint lie inside the pad, the mouse
    rests on it (centre at most 1 cm above resting height, slower than 5 cm/s), the fingers are clear of
    it, and all of this has held for 10 consecutive steps (0.2 s). Success = the stage.

    ## Rewards
    ``sparse``: the stage count. ``dense`` adds ``reach`` = 0.25 (1 - tanh(10 d)) (gripper to mouse) and
    ``place`` = 0.5 (1 - tanh(10 d)) (mouse to the pad's centre, horizontally).

    ## Starting State
    The arm at ALOHA's start pose. The mouse within 3 cm of (0.28, 0.11) m with any heading; the pad
    centred at (0.43, -0.07), turned by up to 0.3 rad.

    ## Episode End
    Terminated on success; truncated after 300 steps (6 s), or on a physics blow-up.

    ## Version History
    - v0: initial version.

    ``gym.make("HGAR-AlohaMouse-v0")``
    """

    instruction = "Pick up the mouse and place it on the mouse pad."
    stage_names = ("mouse_on_pad",)
    state_bodies = ("mouse",)

    def _nominal_layout(self) -> dict:
        return {"mouse_half": MOUSE_HALF[2], "mouse_x": 0.28, "mouse_y": 0.11, "pad_x": 0.43, "pad_y": -0.07}

    def _scene(self, lay: dict) -> tuple[str, str, str]:
        lx, ly, lz = MOUSE_HALF
        objects = f"""
    <body name="pad" mocap="true" pos="{lay['pad_x']} {lay['pad_y']} 0">
      <geom name="pad" type="box" size="{PAD_HALF[0]} {PAD_HALF[1]} {PAD_HALF[2]}" pos="0 0 {PAD_HALF[2]}"
            rgba="0.12 0.14 0.2 1" friction="1.2 0.01 0.001"/>
    </body>
    <body name="mouse" pos="{lay['mouse_x']} {lay['mouse_y']} {lz}">
      <freejoint name="mouse_joint"/>
      <geom type="box" size="{lx} {ly} {lz * 0.75}" pos="0 0 {-lz * 0.25}" mass="0.07" friction="1.2 0.01 0.001"
            condim="4" rgba="0.82 0.82 0.85 1"/>
      <geom type="ellipsoid" size="{lx * 0.98} {ly * 0.98} {lz * 0.5}" pos="0 0 {lz * 0.5}" mass="0.01"
            rgba="0.82 0.82 0.85 1" contype="0" conaffinity="0"/>
      <geom type="box" size="0.01 0.0015 0.001" pos="{lx * 0.55} 0 {lz}" rgba="0.2 0.2 0.2 1" contype="0"
            conaffinity="0"/>
    </body>"""
        return objects, "", ""

    def _place(self, rng: np.random.Generator) -> None:
        lay = self.layout
        dx, dy = rng.uniform(-0.03, 0.03, 2)
        yaw = rng.uniform(-math.pi, math.pi)
        self.data.joint("mouse_joint").qpos[:] = [lay["mouse_x"] + dx, lay["mouse_y"] + dy, MOUSE_HALF[2],
                                                  math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]
        pad_yaw = rng.uniform(-0.3, 0.3)
        self.data.mocap_quat[0] = [math.cos(pad_yaw / 2), 0, 0, math.sin(pad_yaw / 2)]

    def _on_pad_now(self) -> bool:
        m = self.data.body("mouse")
        pad = self.data.body("pad")
        rot_m = m.xmat.reshape(3, 3)
        rot_p = pad.xmat.reshape(3, 3)
        corners = [m.xpos + rot_m @ np.array([sx * MOUSE_HALF[0], sy * MOUSE_HALF[1], 0.0])
                   for sx in (-1, 1) for sy in (-1, 1)]
        local = [rot_p.T @ (c - pad.xpos) for c in corners]
        inside = all(abs(p[0]) <= PAD_HALF[0] and abs(p[1]) <= PAD_HALF[1] for p in local)
        resting = m.xpos[2] < 2 * PAD_HALF[2] + MOUSE_HALF[2] + 0.01
        slow = np.linalg.norm(self.data.joint("mouse_joint").qvel[:3]) < SETTLED_SPEED
        released = self.joint_value("left_finger") > MOUSE_HALF[1] + scene.FINGER_PAD + 0.003
        return bool(inside and resting and slow and released)

    def _after_step(self) -> None:
        stable = self._task_state.get("stable", 0)
        self._task_state["stable"] = stable + 1 if self._on_pad_now() else 0

    def _conditions(self) -> dict[str, bool]:
        return {"mouse_on_pad": self._task_state.get("stable", 0) >= STABLE_STEPS}

    def _dense_terms(self) -> dict[str, float]:
        if self._stages[0]:
            return {"reach": 0.25, "place": 0.5}
        p = self.data.body("mouse").xpos
        grip = self.data.site("grip").xpos
        pad = self.data.body("pad").xpos
        return {"reach": 0.25 * (1 - math.tanh(10 * float(np.linalg.norm(grip - p)))),
                "place": 0.5 * (1 - math.tanh(10 * float(np.hypot(*(p[:2] - pad[:2])))))}


class MouseExpert(WaypointExpert):
    """Grasp the mouse across its width, set it down at the pad's centre, let go, wait."""

    def __init__(self):
        super().__init__(self._plan)

    @staticmethod
    def _plan(info: dict) -> list[Move]:
        def pad(i):
            return np.array([i["layout"]["pad_x"], i["layout"]["pad_y"], 2 * PAD_HALF[2]])

        return pick_and_place("mouse", "mouse_half", pad, math.pi, grip_target(MOUSE_HALF[1]),
                              release_height=0.004)
