"""The H-GAR policy in stable-baselines3's evaluate_policy and in a torchrl rollout."""

import gymnasium as gym
import numpy as np
import torch

import hgar_env  # noqa: F401
from hgar_policy.config import preset
from hgar_policy.normalize import Normalizer
from hgar_policy.policy import HGARPolicy


def untrained_policy():
    cfg = preset("tiny", obs_mode="lowdim", width=32, depth=1, heads=2, head_width=32, head_depth=1,
                 sample_steps=2, instructions=("push",))
    stats = {"action": np.array([[0.0, 0.0], [512.0, 512.0]]), "agent_pos": np.array([[0.0, 0.0], [512.0, 512.0]]),
             "obs": np.stack([np.zeros(20), np.full(20, 512.0)])}
    torch.manual_seed(0)
    return HGARPolicy(cfg, Normalizer.fit(stats)).eval()


def test_sb3_evaluate_policy_runs_the_policy():
    from stable_baselines3.common.evaluation import evaluate_policy

    policy = untrained_policy()
    env = gym.make("HGAR-PushT-v0", obs_type="keypoints", max_episode_steps=12)
    rewards, lengths = evaluate_policy(policy, env, n_eval_episodes=2, return_episode_rewards=True)
    assert lengths == [12, 12] and all(np.isfinite(rewards))
    # SB3 passed episode_start at each reset: each episode began with an empty bank
    assert policy.loop.bank.count.tolist() == [1]


def test_torchrl_rollout_with_init_tracker():
    from torchrl.envs import GymEnv, InitTracker, TransformedEnv

    from hgar_policy.rl import as_tensordict_module

    policy = untrained_policy()
    env = TransformedEnv(GymEnv("HGAR-PushT-v0", obs_type="keypoints"), InitTracker())
    rollout = env.rollout(20, as_tensordict_module(policy))
    assert rollout["action"].shape == (20, 2)
    assert bool(rollout["is_init"][0]) and not bool(rollout["is_init"][1:].any())
    assert policy.loop.bank.count.tolist() == [2]  # chunks at steps 0, 8, 16: two executed chunks banked
