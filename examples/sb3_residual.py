"""stable-baselines3 PPO learning a residual on top of a frozen H-GAR policy (ResiP-style).

    python examples/sb3_residual.py runs/pretrain/pusht_lowdim_tiny/checkpoint --steps 4096

The H-GAR policy executes its chunks; PPO's action corrects each executed action by up to 0.1 of the
normalised action range (``finetune.residual.ResidualEnv``). Prints SB3's ``evaluate_policy`` return of
the combined policy before and after, on the same seeds.
"""

import argparse

from stable_baselines3 import PPO
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from finetune.residual import ResidualEnv
from hgar_policy import HGARPolicy


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint")
    p.add_argument("--steps", type=int, default=4096)
    p.add_argument("--n-steps", type=int, default=512, help="PPO rollout length")
    p.add_argument("--episodes", type=int, default=5, help="evaluation episodes")
    p.add_argument("--max-steps", type=int, help="episode step limit (default: the env's)")
    args = p.parse_args(argv)

    policy = HGARPolicy.from_pretrained(args.checkpoint)
    env = Monitor(ResidualEnv(policy, max_episode_steps=args.max_steps))
    model = PPO("MlpPolicy", env, n_steps=args.n_steps, batch_size=64, learning_rate=3e-4, seed=0, verbose=0)
    env.reset(seed=100000)
    before, _ = evaluate_policy(model, env, n_eval_episodes=args.episodes, deterministic=True)
    model.learn(args.steps)
    env.reset(seed=100000)
    after, _ = evaluate_policy(model, env, n_eval_episodes=args.episodes, deterministic=True)
    print(f"mean return over {args.episodes} episodes: {before:.2f} with the untrained residual, "
          f"{after:.2f} after {args.steps} PPO steps")


if __name__ == "__main__":
    main()
