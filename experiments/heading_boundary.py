"""Where an evaluation's ALOHA failures lie against the expert's grasp-heading boundary.

    python experiments/heading_boundary.py runs/eval/mouse-qs-base runs/eval/mouse-qs-qc-bo4-12

The scripted expert grasps a symmetric object across its width with the wrist at the object's heading
plus a multiple of the symmetry (the mouse: 180 degrees), the one nearest the radial direction from the
arm's base (``hgar_env.aloha.expert.grasp_yaw``). Where the object lies across that direction the choice
flips: on either side of the boundary the demonstrations turn the wrist opposite ways, a bimodal target
that a policy blurs. For each episode of each evaluation directory (its ``episodes.csv`` and
``results.json``) this resets the env at the episode's seed, reads the object's start pose, and puts the
episode in a bin of its angle to the nearest boundary (0: on it; half the symmetry: as far as it gets);
it prints the successes per bin, one column per run.

A diagnostic of past runs, not a use of the library; it made docs/finetuning.md ("what limits best-of-N"
on the mouse).
"""

import argparse
import csv
import json
import math
from pathlib import Path

import gymnasium as gym
import numpy as np

import hgar_env  # noqa: F401  (registers the envs)
from hgar_env.aloha.base import yaw_of

OBJECTS = {"HGAR-AlohaMouse-v0": ("mouse", 180.0)}  # env id -> (the grasped body, its symmetry in degrees)
BINS = (0.0, 9.0, 18.0, 36.0, 54.0, 90.0)  # degrees from the boundary; the mouse's boundary bins


def boundary_angle(object_yaw: float, pos: np.ndarray, symmetry: float) -> float:
    """Degrees from the object's heading to the nearest one where the expert's grasp heading flips (its
    radial direction plus half a symmetry, modulo the symmetry): 0 on it, ``symmetry`` / 2 at most."""
    radial = math.atan2(pos[1], pos[0])
    turns = (radial - object_yaw) / math.radians(symmetry)
    return abs(turns - math.floor(turns) - 0.5) * symmetry


def load_run(path: Path) -> tuple[str, dict[int, int]]:
    """An evaluation directory -> (its env id, {seed: success})."""
    env_id = json.loads((path / "results.json").read_text())["env_id"]
    with open(path / "episodes.csv", newline="") as f:
        return env_id, {int(row["seed"]): int(row["success"]) for row in csv.DictReader(f)}


def start_angles(env_id: str, seeds) -> dict[int, float]:
    """{seed: the grasped object's start angle to the boundary, degrees}."""
    if env_id not in OBJECTS:
        raise SystemExit(f"{env_id}: no symmetric grasped object known here (known: {', '.join(OBJECTS)})")
    body, symmetry = OBJECTS[env_id]
    env = gym.make(env_id, obs_type="state")
    out = {}
    for seed in seeds:
        env.reset(seed=seed)
        pose = env.unwrapped.body_pose(body)
        out[seed] = boundary_angle(yaw_of(pose[3:]), pose[:3], symmetry)
    env.close()
    return out


def table(runs: dict[str, dict[int, int]], angles: dict[int, float], bins=BINS) -> str:
    """Markdown: per bin of the angle, each run's successes out of its episodes there."""
    lines = ["| degrees from the boundary | " + " | ".join(runs) + " |", "|---" * (len(runs) + 1) + "|"]
    for lo, hi in zip(bins, bins[1:]):
        cells = []
        for outcome in runs.values():
            inside = [ok for seed, ok in outcome.items() if lo <= angles[seed] < hi or (hi == bins[-1] and angles[seed] == hi)]
            cells.append(f"{sum(inside)}/{len(inside)}")
        lines.append(f"| {lo:g}-{hi:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="hgar eval output directories")
    args = parser.parse_args()
    loaded = {str(path): load_run(path) for path in args.runs}
    env_ids = {env_id for env_id, _ in loaded.values()}
    if len(env_ids) != 1:
        raise SystemExit(f"the runs evaluate different tasks: {', '.join(sorted(env_ids))}")
    seeds = sorted({seed for _, outcome in loaded.values() for seed in outcome})
    angles = start_angles(env_ids.pop(), seeds)
    print(table({name: outcome for name, (_, outcome) in loaded.items()}, angles))


if __name__ == "__main__":
    main()
