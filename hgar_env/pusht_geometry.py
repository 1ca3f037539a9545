"""Geometry of the PushT scene: the T block's shape, exact coverage, keypoints.

All lengths are in workspace pixels (the table is 512 x 512). A pose is ``(x, y, angle)`` of the T's
body origin, which is the midpoint of the bar's bottom edge; local ``v`` grows from the bar towards the
end of the stem.
"""

from __future__ import annotations

import math

SCALE = 30.0
BAR = ((-60.0, 30.0), (60.0, 30.0), (60.0, 0.0), (-60.0, 0.0))  # 120 x 30, vertex order as the peers
STEM = ((-15.0, 30.0), (-15.0, 120.0), (15.0, 120.0), (15.0, 30.0))  # 30 x 90
# Axis-aligned boxes (u0, u1, v0, v1) of the two rectangles in the body frame. They share an edge and do
# not overlap, so the area of a union is the sum over rectangle pairs.
T_BOXES = ((-60.0, 60.0, 0.0, 30.0), (-15.0, 15.0, 30.0, 120.0))
T_AREA = 120.0 * 30.0 + 30.0 * 90.0
# Corners of the T's convex hull: the extreme points of the shape in any direction.
HULL = ((-60.0, 0.0), (60.0, 0.0), (60.0, 30.0), (15.0, 120.0), (-15.0, 120.0), (-60.0, 30.0))
COG = (0.0, 45.0)  # centre of gravity in the body frame: the mean of the two rectangles' centroids
HULL_RADIUS = max(math.hypot(u - COG[0], v - COG[1]) for u, v in HULL)  # 76.5: reach from the CoG
# Keypoints: the 8 rectangle corners (bar, then stem) and the CoG, in the body frame.
KEYPOINTS = BAR + STEM + (COG,)
# How far a keypoint can lie from the body origin (the stem's far corners, 121 px). The peers' reset may
# leave the T overlapping a wall, so keypoints are bounded through the origin, which stays on the table.
KEYPOINT_REACH = max(math.hypot(u, v) for u, v in KEYPOINTS)


def to_world(pose: tuple[float, float, float], points) -> list[tuple[float, float]]:
    """Body-frame points -> world points for a T at ``pose``."""
    x, y, a = pose
    c, s = math.cos(a), math.sin(a)
    return [(x + c * u - s * v, y + s * u + c * v) for u, v in points]


def _clip_area(poly: list[tuple[float, float]], box: tuple[float, float, float, float]) -> float:
    """Area of a convex polygon clipped to an axis-aligned box (Sutherland-Hodgman, then shoelace)."""
    u0, u1, v0, v1 = box
    for axis, bound, keep_above in ((0, u0, True), (0, u1, False), (1, v0, True), (1, v1, False)):
        out = []
        n = len(poly)
        for i in range(n):
            p, q = poly[i], poly[(i + 1) % n]
            dp = p[axis] - bound if keep_above else bound - p[axis]
            dq = q[axis] - bound if keep_above else bound - q[axis]
            if dp >= 0.0:
                out.append(p)
            if (dp >= 0.0) != (dq >= 0.0):
                t = dp / (dp - dq)
                out.append((p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])))
        poly = out
        if len(poly) < 3:
            return 0.0
    area = 0.0
    for i in range(len(poly)):
        (x0, y0), (x1, y1) = poly[i], poly[(i + 1) % len(poly)]
        area += x0 * y1 - x1 * y0
    return 0.5 * abs(area)


def coverage(block: tuple[float, float, float], goal: tuple[float, float, float]) -> float:
    """Exact area(goal T & block T) / area(goal T), for two T poses."""
    # Work in the goal's frame, where the goal's rectangles are axis-aligned boxes.
    gx, gy, ga = goal
    bx, by, ba = block
    c, s = math.cos(ga), math.sin(ga)
    dx, dy = bx - gx, by - gy
    rx, ry, ra = c * dx + s * dy, -s * dx + c * dy, ba - ga  # block pose in the goal frame
    rc, rs = math.cos(ra), math.sin(ra)
    inter = 0.0
    for (bu, bv), b_radius, (u0, u1, v0, v1) in zip(_BOX_CENTRES, _BOX_RADII, T_BOXES):
        # the block rectangle's centre in the goal frame
        mx, my = rx + rc * bu - rs * bv, ry + rs * bu + rc * bv
        rect = None
        for (gu, gv), g_radius, box in zip(_BOX_CENTRES, _BOX_RADII, T_BOXES):
            if (mx - gu) ** 2 + (my - gv) ** 2 >= (b_radius + g_radius) ** 2:
                continue  # bounding circles apart: no overlap
            if rect is None:
                rect = to_world((rx, ry, ra), ((u0, v0), (u1, v0), (u1, v1), (u0, v1)))
            inter += _clip_area(rect, box)
    return inter / T_AREA


_BOX_CENTRES = tuple(((u0 + u1) / 2, (v0 + v1) / 2) for u0, u1, v0, v1 in T_BOXES)
_BOX_RADII = tuple(math.hypot(u1 - u0, v1 - v0) / 2 for u0, u1, v0, v1 in T_BOXES)


def keypoints(pose: tuple[float, float, float]) -> list[tuple[float, float]]:
    """The 9 keypoints of a T at ``pose`` in world pixels (see ``KEYPOINTS``)."""
    return to_world(pose, KEYPOINTS)


def wall_penetration(x: float, y: float, angle: float, lo: float, hi: float) -> float:
    """How far (px) a T at pose (x, y, angle) reaches outside the square [lo, hi]^2; <= 0 inside."""
    c, s = math.cos(angle), math.sin(angle)
    xs = [c * u - s * v for u, v in HULL]
    ys = [s * u + c * v for u, v in HULL]
    return max(lo - x - min(xs), x + max(xs) - hi, lo - y - min(ys), y + max(ys) - hi)
