"""Make an env, roll out the scripted expert, save a strip of frames.

    python examples/rollout.py --task pusht-m --seed 3 --out docs/pusht_m_expert.png
"""

import argparse

import gymnasium as gym
import imageio.v3 as iio
import numpy as np

import hgar_env


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="pusht")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frames", type=int, default=5, help="frames in the strip")
    parser.add_argument("--size", type=int, default=192, help="frame width and height, px")
    parser.add_argument("--out", default="rollout.png")
    args = parser.parse_args(argv)

    env = gym.make(hgar_env.env_id(args.task), render_mode="rgb_array", render_width=args.size,
                   render_height=args.size)
    expert = hgar_env.make_expert(args.task)
    obs, info = env.reset(seed=args.seed)
    expert.reset()
    frames, total = [env.render()], 0.0
    while True:
        obs, reward, terminated, truncated, info = env.step(expert.act(info))
        frames.append(env.render())
        total += reward
        if terminated or truncated:
            break
    picks = np.linspace(0, len(frames) - 1, args.frames).round().astype(int)
    gap = np.full((args.size, 4, 3), 255, np.uint8)
    strip = np.concatenate([x for i in picks for x in (frames[i], gap)][:-1], axis=1)
    iio.imwrite(args.out, strip)
    print(f"{args.task} seed {args.seed}: {len(frames) - 1} steps, success {info['is_success']}, "
          f"final coverage {info['coverage']:.3f}; wrote {args.out}")


if __name__ == "__main__":
    main()
