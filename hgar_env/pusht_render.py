"""Anti-aliased NumPy rasteriser for the PushT scene, at any image size.

The peers draw at 512 x 512 with pygame and resize; drawing straight at the requested size from signed
distances costs a fraction of that. Only the bounding boxes of the moving shapes are touched, and the
layers that did not change (background and goal; the T when it did not move) are cached.
"""

from __future__ import annotations

import math

import numpy as np

from hgar_env.errors import UserError
from hgar_env.pusht_geometry import HULL, to_world

WORKSPACE = 512.0
WALL_LO, WALL_HI, WALL_RADIUS = 5.0, 506.0, 2.0
WHITE = (255, 255, 255)
WALL_COLOR = (211, 211, 211)  # LightGray, as the peers
GOAL_COLOR = (144, 238, 144)  # LightGreen
BLOCK_COLOR = (119, 136, 153)  # LightSlateGray
AGENT_COLOR = (65, 105, 225)  # RoyalBlue
AGENT_RADIUS = 15.0


class PushTRenderer:
    """Draws frames of one size. ``frame()`` returns a fresh ``(height, width, 3)`` uint8 array."""

    def __init__(self, width: int, height: int):
        if width < 1 or height < 1:
            raise UserError(f"image size must be positive, got {width} x {height}")
        self.width, self.height = width, height
        self._sx, self._sy = WORKSPACE / width, WORKSPACE / height
        self._inv_px = 2.0 / (self._sx + self._sy)  # signed distance (px of workspace) -> image pixels
        self._xs = (np.arange(width) + 0.5) * self._sx  # world x of each column's centre
        self._ys = (np.arange(height) + 0.5) * self._sy
        self._walls = self._make_walls()
        self._background = self._walls
        self._goal = None
        self._block_key = None
        self._with_block = None

    def _make_walls(self) -> np.ndarray:
        img = np.full((self.height, self.width, 3), 255, dtype=np.uint8)
        x, y = self._xs[None, :], self._ys[:, None]
        # distance to the nearest of the four wall lines, limited to their extent (a square outline)
        d_vert = np.minimum(np.abs(x - WALL_LO), np.abs(x - WALL_HI)) + np.maximum(
            0.0, np.maximum(WALL_LO - y, y - WALL_HI)
        )
        d_horz = np.minimum(np.abs(y - WALL_LO), np.abs(y - WALL_HI)) + np.maximum(
            0.0, np.maximum(WALL_LO - x, x - WALL_HI)
        )
        sd = WALL_RADIUS - np.minimum(d_vert, d_horz)
        alpha = np.clip(sd * self._inv_px + 0.5, 0.0, 1.0)
        self._blend(img, (slice(None), slice(None)), alpha, WALL_COLOR)
        return img

    def set_goal(self, goal_pose) -> None:
        """Draw the goal T (light green) into the cached background."""
        goal = tuple(float(g) for g in goal_pose)
        if goal == self._goal:
            return
        self._goal = goal
        self._background = self._walls.copy()
        self.paint_t(self._background, goal, GOAL_COLOR)
        self._block_key = None

    def frame(self, block_pose, agent_xy) -> np.ndarray:
        """The scene: background and goal, the T block, the agent on top."""
        key = tuple(block_pose)
        if key != self._block_key:
            self._with_block = self._background.copy()
            self.paint_t(self._with_block, key, BLOCK_COLOR)
            self._block_key = key
        img = self._with_block.copy()
        self.paint_disc(img, agent_xy, AGENT_RADIUS, AGENT_COLOR)
        return img

    def target_image(self, goal_pose) -> np.ndarray:
        """The goal alone: the T block drawn at ``goal_pose`` on the empty table, no agent."""
        img = self._walls.copy()
        self.paint_t(img, tuple(float(g) for g in goal_pose), BLOCK_COLOR)
        return img

    # -- shapes -----------------------------------------------------------------------------------------
    def _box(self, xmin, xmax, ymin, ymax):
        """Pixel index ranges covering a world-space box, one pixel of margin for anti-aliasing."""
        c0 = max(0, int(math.floor(xmin / self._sx)) - 1)
        c1 = min(self.width, int(math.ceil(xmax / self._sx)) + 1)
        r0 = max(0, int(math.floor(ymin / self._sy)) - 1)
        r1 = min(self.height, int(math.ceil(ymax / self._sy)) + 1)
        return r0, r1, c0, c1

    def paint_t(self, img: np.ndarray, pose, color) -> None:
        x, y, a = pose
        hull = to_world(pose, HULL)
        xs = [p[0] for p in hull]
        ys = [p[1] for p in hull]
        r0, r1, c0, c1 = self._box(min(xs), max(xs), min(ys), max(ys))
        if r0 >= r1 or c0 >= c1:
            return
        c, s = math.cos(a), math.sin(a)
        dx = self._xs[None, c0:c1] - x  # (1, w)
        dy = self._ys[r0:r1, None] - y  # (h, 1)
        au = np.abs(c * dx + s * dy)  # (h, w) |u| in the body frame
        v = c * dy - s * dx  # (h, w)
        edge_v = np.minimum(v, 30.0 - v)
        # The stem is taken over v in [0, 120] so that bar and stem overlap instead of meeting at a seam.
        sd = np.maximum(np.minimum(60.0 - au, edge_v), np.minimum(15.0 - au, np.minimum(v, 120.0 - v)))
        alpha = np.clip(sd * self._inv_px + 0.5, 0.0, 1.0)
        self._blend(img, (slice(r0, r1), slice(c0, c1)), alpha, color)

    def paint_disc(self, img: np.ndarray, center, radius: float, color) -> None:
        x, y = center
        r0, r1, c0, c1 = self._box(x - radius, x + radius, y - radius, y + radius)
        if r0 >= r1 or c0 >= c1:
            return
        dx = self._xs[None, c0:c1] - x
        dy = self._ys[r0:r1, None] - y
        sd = radius - np.sqrt(dx * dx + dy * dy)
        alpha = np.clip(sd * self._inv_px + 0.5, 0.0, 1.0)
        self._blend(img, (slice(r0, r1), slice(c0, c1)), alpha, color)

    @staticmethod
    def _blend(img: np.ndarray, region, alpha: np.ndarray, color) -> None:
        patch = img[region].astype(np.float32)
        patch += alpha[..., None].astype(np.float32) * (np.asarray(color, np.float32) - patch)
        img[region] = (patch + 0.5).astype(np.uint8)
