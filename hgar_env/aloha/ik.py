"""Damped-least-squares inverse kinematics of the arm's ``grip`` site on MuJoCo's Jacobians.

``ArmIK`` owns a private MjData of an arm-only copy of the scene (objects do not change the arm's
kinematics), so solving never disturbs a running simulation. Orientation targets are rotation matrices
of the gripper link; ``top_down(yaw)`` gives the one that points the fingers straight down.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from hgar_env.aloha import scene


def top_down(yaw: float) -> np.ndarray:
    """Gripper orientation (3 x 3, columns = gripper x, y, z in the world) with the approach axis straight
    down and the fingers opening along (-sin yaw, cos yaw, 0): ``yaw`` is the direction the wrist faces."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[0.0, -s, c], [0.0, c, s], [-1.0, 0.0, 0.0]])


def pitched(yaw: float, pitch: float) -> np.ndarray:
    """Gripper orientation with the approach axis ``pitch`` rad below the horizontal, facing ``yaw``."""
    c, s, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    x = np.array([c * cp, s * cp, -sp])
    y = np.array([-s, c, 0.0])
    return np.stack([x, y, np.cross(x, y)], axis=1)


class ArmIK:
    def __init__(self, damping: float = 0.05, rot_weight: float = 0.3):
        self.model = mujoco.MjModel.from_xml_string(scene.scene_xml())
        self.data = mujoco.MjData(self.model)
        self.site = self.model.site("grip").id
        self.dofs = np.array([self.model.joint(n).dofadr[0] for n in scene.ARM_JOINTS])
        self.qadr = np.array([self.model.joint(n).qposadr[0] for n in scene.ARM_JOINTS])
        self.damping, self.rot_weight = damping, rot_weight
        self._jp = np.zeros((3, self.model.nv))
        self._jr = np.zeros((3, self.model.nv))

    def forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Grip-site position (3,) and gripper rotation (3, 3) at arm joints ``q`` (6,)."""
        self.data.qpos[self.qadr] = q
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.site_xpos[self.site].copy(), self.data.site_xmat[self.site].reshape(3, 3).copy()

    def solve(self, pos, rot, q0, iters: int = 60, tol: float = 2e-4,
              free: tuple[int, ...] = (0, 1, 2, 4, 5)) -> tuple[np.ndarray, float]:
        """Arm joints (6,) that bring the grip site to ``pos`` with orientation ``rot``, from ``q0``; and
        the remaining position error (m). Joint ranges are respected by clipping after each step.

        Only the joints in ``free`` move. The default holds the forearm roll: any top-down pose is
        reachable without it (the approach axis lies in the arm's vertical plane), and with it free the
        solver drifts to the flipped wrist (roll at pi, a joint limit), where grasps shake loose."""
        q = np.array(q0, dtype=np.float64)
        lo, hi = scene.JOINT_RANGES.T
        pos, rot = np.asarray(pos, float), np.asarray(rot, float)
        err_p = np.inf
        for _ in range(iters):
            cur_p, cur_r = self.forward(q)
            err_p_vec = pos - cur_p
            err_r = 0.5 * sum(np.cross(cur_r[:, i], rot[:, i]) for i in range(3))
            err_p = float(np.linalg.norm(err_p_vec))
            if err_p < tol and np.linalg.norm(err_r) < 10 * tol:
                break
            mujoco.mj_comPos(self.model, self.data)
            mujoco.mj_jacSite(self.model, self.data, self._jp, self._jr, self.site)
            cols = self.dofs[list(free)]
            J = np.vstack([self._jp[:, cols], self.rot_weight * self._jr[:, cols]])  # (6, F)
            e = np.concatenate([err_p_vec, self.rot_weight * err_r])
            dq = np.zeros(6)
            dq[list(free)] = J.T @ np.linalg.solve(J @ J.T + self.damping ** 2 * np.eye(6), e)
            step = np.abs(dq).max()
            if step > 0.3:  # keep each step inside the linearisation's validity
                dq *= 0.3 / step
            q = np.clip(q + dq, lo, hi)
        return q, err_p
