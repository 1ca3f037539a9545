"""HGAR-AlohaPlacement-v0: put the cube into the plate, and then the toy into the bowl (H-GAR Task 1)."""

from __future__ import annotations

import math

import numpy as np

from hgar_env.aloha import scene
from hgar_env.aloha.base import AlohaTask
from hgar_env.aloha.expert import Move, WaypointExpert, pick_and_place

PLATE_TOP = 0.008  # m above the table
BOWL_WALL = 0.04  # height of the bowl's wall
BOWL_FLOOR = 0.006
BOWL_WALL_SEGMENTS = 16
TOY_KINDS = ("duck", "bear", "can")
SETTLED_SPEED = 0.05  # m/s: an object slower than this rests


def rgba(text: str) -> str:
    return f"{text} 1"


def toy_xml(kind: str, half: float, colour: str) -> str:
    """A graspable toy of half height ``half`` whose centre is the body origin; each stands on a flat base
    (a round toy would roll away when set down)."""
    c = rgba(colour)
    common = f'friction="1.2 0.01 0.001" condim="4" rgba="{c}"'
    r = half
    if kind == "can":
        return f'<geom type="cylinder" size="{0.9 * r} {r}" mass="0.03" {common}/>'
    if kind == "bear":  # a torso, a head on top, two ears
        return (f'<geom type="box" size="{0.75 * r} {0.9 * r} {0.7 * r}" pos="0 0 {-0.3 * r}" mass="0.025" {common}/>'
                f'<geom type="sphere" size="{0.55 * r}" pos="0 0 {0.75 * r}" mass="0.004" {common}/>'
                f'<geom type="sphere" size="{0.2 * r}" pos="0 {0.4 * r} {1.2 * r}" mass="0.0005" {common}/>'
                f'<geom type="sphere" size="{0.2 * r}" pos="0 {-0.4 * r} {1.2 * r}" mass="0.0005" {common}/>')
    # duck: a round body on a flat base, a head over its front and a beak
    return (f'<geom type="sphere" size="{r}" pos="0 0 {0.1 * r}" mass="0.02" {common}/>'
            f'<geom type="cylinder" size="{0.75 * r} {0.2 * r}" pos="0 0 {-0.8 * r}" mass="0.005" {common}/>'
            f'<geom type="sphere" size="{0.5 * r}" pos="{0.55 * r} 0 {0.8 * r}" mass="0.003" {common}/>'
            f'<geom type="box" size="{0.3 * r} {0.2 * r} {0.1 * r}" pos="{1.1 * r} 0 {0.8 * r}" mass="0.001" '
            f'rgba="0.95 0.55 0.1 1" contype="0" conaffinity="0"/>')


def toy_grasp(layout: dict) -> tuple[float, float]:
    """(heading symmetry, finger target) of a top-down grasp of the layout's toy across its y axis."""
    kind, r = layout["toy_kind"], layout["toy_half"]
    symmetry = {"duck": 2 * math.pi, "bear": math.pi, "can": 2 * math.pi}[kind]
    half_width = {"duck": r, "bear": 0.9 * r, "can": 0.9 * r}[kind]
    return symmetry, grip_target(half_width)


class AlohaPlacementEnv(AlohaTask):
    """Put the cube into the plate, and then put the toy into the bowl.

    ## Description
    The paper's first real-world task on one ALOHA arm: a cube and a toy (a duck by default) lie on the
    table's near half, a plate and a bowl on its far half. The arm must place the cube in the plate first,
    then the toy in the bowl.

    ## Action Space / Observation Space
    As every ALOHA task (``hgar_env.aloha.base``): 7 absolute joint targets; ``pixels_top``,
    ``pixels_left_wrist``, ``agent_pos`` and, with ``environment_state=True``, the poses of ``cube`` and
    ``toy`` (14 values).

    ## Stages and success
    1. ``cube_in_plate``: the cube's centre lies within the plate's radius less 1.5 cm, it rests on the
       plate (its centre at most 1.2 cm above resting height) and moves slower than 5 cm/s.
    2. ``toy_in_bowl`` (after 1): the toy's centre lies inside the bowl's wall less 1 cm, below the
       rim, at rest.
    Success: both stages done and the cube still in the plate.

    ## Rewards
    ``sparse``: the stage count. ``dense`` adds ``reach`` = 0.25 (1 - tanh(10 d)) for the gripper's
    distance to the object of the current stage and ``place`` = 0.5 (1 - tanh(10 d)) for that object's
    horizontal distance to its target.

    ## Starting State
    The arm at ALOHA's start pose, gripper open. The cube within 2.5 cm of (0.28, 0.10) m with a
    random heading, the toy within 2.5 cm of (0.28, -0.10); plate at (0.44, 0.13), bowl at (0.44, -0.13).
    ``randomize=True`` (the paper's augmented task) draws object colours, the cube's size (3.6 to 4.8 cm),
    the toy's kind (duck, bear, can) and size, and the layout: the fixtures' sides swap and every position
    moves.

    ## Episode End
    Terminated on success; truncated after 600 steps (12 s), or on a physics blow-up.

    ## Version History
    - v0: initial version.

    ``gym.make("HGAR-AlohaPlacement-v0", randomize=True)``
    """

    instruction = "Put the cube into the plate, and then put the toy into the bowl."
    stage_names = ("cube_in_plate", "toy_in_bowl")
    state_bodies = ("cube", "toy")
    randomizable = True

    def _nominal_layout(self) -> dict:
        return {"cube_half": 0.02, "cube_rgba": "0.85 0.12 0.12", "toy_kind": "duck", "toy_half": 0.021,
                "toy_rgba": "0.95 0.85 0.1", "plate_x": 0.44, "plate_y": 0.13, "plate_r": 0.075,
                "plate_rgba": "0.95 0.95 0.95", "bowl_x": 0.44, "bowl_y": -0.13, "bowl_r": 0.07,
                "bowl_rgba": "0.2 0.45 0.85", "cube_x": 0.28, "cube_y": 0.10, "toy_x": 0.28, "toy_y": -0.10,
                "jitter": 0.025}

    def _random_layout(self, rng: np.random.Generator) -> dict:
        def colour():
            return " ".join(f"{v:.3f}" for v in rng.uniform(0.1, 0.95, 3))

        side = rng.choice([-1.0, 1.0])  # which side the cube and plate take
        return {"cube_half": float(rng.uniform(0.018, 0.024)), "cube_rgba": colour(),
                "toy_kind": str(rng.choice(TOY_KINDS)), "toy_half": float(rng.uniform(0.018, 0.023)),
                "toy_rgba": colour(), "plate_x": float(rng.uniform(0.41, 0.47)),
                "plate_y": float(side * rng.uniform(0.11, 0.16)), "plate_r": float(rng.uniform(0.07, 0.085)),
                "plate_rgba": colour(), "bowl_x": float(rng.uniform(0.41, 0.47)),
                "bowl_y": float(-side * rng.uniform(0.11, 0.16)), "bowl_r": float(rng.uniform(0.065, 0.08)),
                "bowl_rgba": colour(), "cube_x": float(rng.uniform(0.25, 0.31)),
                "cube_y": float(side * rng.uniform(0.07, 0.13)), "toy_x": float(rng.uniform(0.25, 0.31)),
                "toy_y": float(-side * rng.uniform(0.07, 0.13)), "jitter": 0.015}

    def _scene(self, lay: dict) -> tuple[str, str, str]:
        r, wall_t = lay["bowl_r"], 0.005
        seg = 2 * math.pi * r / BOWL_WALL_SEGMENTS / 2 + 0.002
        walls = "".join(
            f'<geom type="box" size="{wall_t} {seg:.4f} {BOWL_WALL / 2}" rgba="{rgba(lay["bowl_rgba"])}" '
            f'pos="{r * math.cos(a):.4f} {r * math.sin(a):.4f} {BOWL_WALL / 2}" euler="0 0 {a:.4f}"/>'
            for a in np.linspace(0, 2 * math.pi, BOWL_WALL_SEGMENTS, endpoint=False))
        h = lay["cube_half"]
        objects = f"""
    <body name="plate" pos="{lay['plate_x']} {lay['plate_y']} 0">
      <geom type="cylinder" size="{lay['plate_r']} {PLATE_TOP / 2}" pos="0 0 {PLATE_TOP / 2}"
            rgba="{rgba(lay['plate_rgba'])}"/>
    </body>
    <body name="bowl" pos="{lay['bowl_x']} {lay['bowl_y']} 0">
      <geom type="cylinder" size="{r} {BOWL_FLOOR / 2}" pos="0 0 {BOWL_FLOOR / 2}" rgba="{rgba(lay['bowl_rgba'])}"/>
      {walls}
    </body>
    <body name="cube" pos="{lay['cube_x']} {lay['cube_y']} {h}">
      <freejoint name="cube_joint"/>
      <geom type="box" size="{h} {h} {h}" mass="0.03" friction="1.2 0.01 0.001" condim="4"
            rgba="{rgba(lay['cube_rgba'])}"/>
    </body>
    <body name="toy" pos="{lay['toy_x']} {lay['toy_y']} {lay['toy_half']}">
      <freejoint name="toy_joint"/>
      {toy_xml(lay['toy_kind'], lay['toy_half'], lay['toy_rgba'])}
    </body>"""
        return objects, "", ""

    def _place(self, rng: np.random.Generator) -> None:
        lay = self.layout
        for name, half in (("cube", lay["cube_half"]), ("toy", lay["toy_half"])):
            dx, dy = rng.uniform(-lay["jitter"], lay["jitter"], 2)
            yaw = rng.uniform(-math.pi, math.pi) if name == "cube" else rng.uniform(-0.6, 0.6)
            self.data.joint(f"{name}_joint").qpos[:] = [lay[f"{name}_x"] + dx, lay[f"{name}_y"] + dy, half,
                                                         math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]

    def _rests_in(self, obj: str, centre: np.ndarray, radius: float, max_z: float) -> bool:
        p = self.data.body(obj).xpos
        speed = float(np.linalg.norm(self.data.joint(f"{obj}_joint").qvel[:3]))
        return bool(np.hypot(*(p[:2] - centre)) < radius and p[2] < max_z and speed < SETTLED_SPEED)

    def _conditions(self) -> dict[str, bool]:
        lay = self.layout
        plate = np.array([lay["plate_x"], lay["plate_y"]])
        bowl = np.array([lay["bowl_x"], lay["bowl_y"]])
        return {
            "cube_in_plate": self._rests_in("cube", plate, lay["plate_r"] - 0.015,
                                            PLATE_TOP + lay["cube_half"] + 0.012),
            "toy_in_bowl": self._rests_in("toy", bowl, lay["bowl_r"] - 0.01, BOWL_FLOOR + lay["toy_half"] + 0.012),
        }

    def _success(self) -> bool:
        return all(self._stages) and self._conditions()["cube_in_plate"]

    def _dense_terms(self) -> dict[str, float]:
        lay = self.layout
        obj, target = ("cube", "plate") if not self._stages[0] else ("toy", "bowl")
        if all(self._stages):
            return {"reach": 0.25, "place": 0.5}
        p = self.data.body(obj).xpos
        grip = self.data.site("grip").xpos
        d_place = float(np.hypot(p[0] - lay[f"{target}_x"], p[1] - lay[f"{target}_y"]))
        return {"reach": 0.25 * (1 - math.tanh(10 * float(np.linalg.norm(grip - p)))),
                "place": 0.5 * (1 - math.tanh(10 * d_place))}


def grip_target(half_width: float) -> float:
    """The finger target that squeezes an object of half width ``half_width`` by 1.2 cm per finger (2.4 N at kp 200)."""
    return max(scene.GRIPPER_RANGE[0], half_width + scene.FINGER_PAD - 0.012)


class PlacementExpert(WaypointExpert):
    """Pick the cube, place it in the plate; pick the toy, place it in the bowl."""

    def __init__(self):
        super().__init__(self._plan)

    @staticmethod
    def _plan(info: dict) -> list[Move]:
        lay = info["layout"]

        def plate(i):
            return np.array([i["layout"]["plate_x"], i["layout"]["plate_y"], PLATE_TOP])

        def bowl(i):
            return np.array([i["layout"]["bowl_x"], i["layout"]["bowl_y"], BOWL_FLOOR])

        return (pick_and_place("cube", "cube_half", plate, math.pi / 2, grip_target(lay["cube_half"]))
                + pick_and_place("toy", "toy_half", bowl, *toy_grasp(lay), release_height=0.015))
