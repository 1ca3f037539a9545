"""Play each ALOHA task's scripted expert; write a contact sheet (and a GIF) of its two cameras per task.

    python examples/aloha_expert_video.py --out runs/aloha_frames
    python examples/aloha_expert_video.py --tasks aloha-drawer --randomize --seed 4 --gif

Each sheet shows the ``top`` camera over the ``left_wrist`` camera at evenly spaced steps of the episode,
captioned with the stages done. ``--readme`` also writes docs/aloha_tasks.png: one mid-episode top view
per task, side by side (the README's picture).
"""

import argparse
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import imageio.v3 as iio
import numpy as np

import hgar_env

TASKS = ("aloha-placement", "aloha-drawer", "aloha-mouse", "aloha-towel")


def play(task: str, seed: int, size: int, randomize: bool, max_steps: int | None):
    kwargs = {"randomize": True} if randomize else {}
    env = gym.make(hgar_env.env_id(task), image_size=size, **kwargs)
    expert = hgar_env.make_expert(task)
    obs, info = env.reset(seed=seed)
    expert.reset()
    frames, stages = [], []
    while True:
        frames.append(np.concatenate([obs["pixels_top"], obs["pixels_left_wrist"]], axis=0))  # (2S, S, 3)
        stages.append(info["stage"])
        obs, _, terminated, truncated, info = env.step(expert.act(info))
        if terminated or truncated or (max_steps and len(frames) >= max_steps):
            break
    frames.append(np.concatenate([obs["pixels_top"], obs["pixels_left_wrist"]], axis=0))
    stages.append(info["stage"])
    env.close()
    return frames, stages, info


def caption(frame: np.ndarray, done: int, total: int) -> np.ndarray:
    """A bar under the frame: one cell per stage, green when done."""
    h = max(4, frame.shape[1] // 16)
    bar = np.full((h, frame.shape[1], 3), 40, np.uint8)
    cells = np.array_split(np.arange(frame.shape[1]), total)
    for i, cols in enumerate(cells):
        bar[1:-1, cols[1:-1]] = (60, 200, 90) if i < done else (90, 90, 90)
    return np.concatenate([frame, bar], axis=0)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(TASKS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--size", type=int, default=160, help="camera image width and height, px")
    parser.add_argument("--frames", type=int, default=8, help="frames per sheet")
    parser.add_argument("--randomize", action="store_true", help="the augmented scenes (placement, drawer)")
    parser.add_argument("--max-steps", type=int, help="stop an episode early (for smoke tests)")
    parser.add_argument("--gif", action="store_true", help="also write the whole episode as a GIF")
    parser.add_argument("--readme", action="store_true", help="also write docs/aloha_tasks.png")
    parser.add_argument("--out", default="runs/aloha_frames")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    overview = []
    for task in args.tasks:
        frames, stages, info = play(task, args.seed, args.size, args.randomize, args.max_steps)
        total = len(info["stages"])
        picks = np.linspace(0, len(frames) - 1, args.frames).round().astype(int)
        sheet = np.concatenate([caption(frames[i], stages[i], total) for i in picks], axis=1)
        iio.imwrite(out / f"{task}.png", sheet)
        if args.gif:
            iio.imwrite(out / f"{task}.gif", [caption(f, s, total) for f, s in zip(frames[::2], stages[::2])],
                        duration=40, loop=0)
        overview.append(frames[int(len(frames) * 0.45)][: args.size])  # the top view, mid-episode
        flags = ", ".join(f"{k} {'yes' if v else 'no'}" for k, v in info["stages"].items())
        print(f"{task} seed {args.seed}: {len(frames) - 1} steps, success {info['is_success']} ({flags}) "
              f"-> {out / f'{task}.png'}")
    if args.readme:
        Path("docs").mkdir(exist_ok=True)
        iio.imwrite("docs/aloha_tasks.png", np.concatenate(overview, axis=1))


if __name__ == "__main__":
    main()
