"""Single-arm ALOHA tasks of the H-GAR paper in MuJoCo: placement, drawer, mouse, towel (and experts).

One file per task on one shared scene (``scene``: the arm, table and cameras), the common env
machinery in ``base``, damped-least-squares IK in ``ik`` and the waypoint executor of the scripted
experts in ``expert``. Importing this package loads MuJoCo; ``import hgar_env`` does not.
"""

import os

# MuJoCo picks its OpenGL backend when it is first imported: without a display, render offscreen (EGL)
if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"
