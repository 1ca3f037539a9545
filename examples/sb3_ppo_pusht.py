"""The envs train with stable-baselines3 out of the box: PPO on PushT's state observation.

    python examples/sb3_ppo_pusht.py --steps 20000

Actions are rescaled to [-1, 1] (SB3's advice for Box actions); the observation is the 5-number state.
Prints the mean PushT score (best clip(coverage / 0.95) per episode) of the trained policy.
"""

import argparse

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import RescaleAction
from stable_baselines3 import PPO

import hgar_env  # noqa: F401


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=20000)
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--max-steps", type=int, default=300)
    args = p.parse_args(argv)

    def make():
        return RescaleAction(gym.make("HGAR-PushT-v0", obs_type="state", max_episode_steps=args.max_steps), -1.0, 1.0)

    model = PPO("MlpPolicy", make(), n_steps=1024, batch_size=64, seed=0, verbose=0)
    model.learn(args.steps)
    env, scores = make(), []
    for seed in range(100000, 100000 + args.episodes):
        obs, _ = env.reset(seed=seed)
        best, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(model.predict(obs, deterministic=True)[0])
            best, done = max(best, reward), terminated or truncated
        scores.append(best)
    print(f"PPO on HGAR-PushT-v0 (state), {args.steps} steps: mean score {np.mean(scores):.3f} over {args.episodes} seeds")


if __name__ == "__main__":
    main()
