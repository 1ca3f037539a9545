"""DSRL (finetune.dsrl): the chain from a given noise, the noise-space VecEnv, and SAC learning on a bandit."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces

from finetune.chunk_env import ChunkEnv
from finetune.dsrl import DSRLArgs, SteerVecEnv, deterministic, noise_observation, steer, steered_chunks
from tests.test_finetune import tiny_policy


def raw_obs(env_obs: dict) -> dict:
    return {k: env_obs[k][None] for k in ("observation", "bank_entries", "bank_count")}


def test_the_chain_from_a_given_noise_is_the_policy_s_own_chain_from_that_noise():
    policy = tiny_policy()
    env = ChunkEnv(policy)
    obs, _ = env.reset(seed=0)
    noise = torch.randn(1, policy.cfg.horizon, policy.cfg.action_dim, generator=torch.Generator().manual_seed(5))
    chunk = steered_chunks(policy, raw_obs(obs), noise)
    # the closed loop, steered to the same noise, executes the same actions
    policy.initial_noise = lambda tokens: noise
    policy.reset(1)
    own = np.stack([policy.select_action(obs["observation"][-1], episode_start=i == 0) for i in range(8)])
    np.testing.assert_allclose(own, chunk[0], rtol=1e-5, atol=1e-4)
    other = steered_chunks(policy, raw_obs(obs), -noise)
    assert np.abs(other - chunk).max() > 1.0  # the noise steers the chunk
    with pytest.raises(ValueError, match="x_T has shape"):
        steered_chunks(policy, raw_obs(obs), noise[:, :4])


def test_a_stochastic_fine_tuned_sampler_is_made_deterministic_with_the_same_weights():
    policy = tiny_policy()
    policy.cfg = policy.net.cfg = policy.cfg.replace(sample_eta=1.0, sample_min_std=0.02)
    det = deterministic(policy)
    assert det.cfg.sample_eta == 0 and det.cfg.sample_min_std == 0
    for (k, a), (_, b) in zip(policy.state_dict().items(), det.state_dict().items()):
        assert torch.equal(a, b), k


def test_the_vec_env_auto_resets_and_marks_time_limits_as_sb3_expects():
    policy = tiny_policy()
    venv = SteerVecEnv(policy, None, 2, reward="progress", noise_bound=1.5)
    venv.envs = [ChunkEnv(policy, max_episode_steps=12, seeds=(7 + i, 2), reward="progress") for i in range(2)]
    obs = venv.reset()
    assert obs.shape == (2, policy.cfg.n_obs_steps * policy.cfg.lowdim_dim) and obs[0] in venv.observation_space
    actions = np.zeros((2, *venv.action_space.shape), np.float32)
    venv.step_async(actions)
    _, _, dones, infos = venv.step_wait()
    assert not dones.any() and [i["episode_seed"] for i in infos] == [7, 8]
    venv.step_async(actions)
    obs2, _, dones, infos = venv.step_wait()  # the 12-step limit ends both episodes inside the second chunk
    assert dones.all() and all(i["TimeLimit.truncated"] and i["executed_steps"] == 4 for i in infos)
    assert infos[0]["terminal_observation"].shape == obs.shape[1:]
    venv.step_async(actions)
    _, _, _, infos = venv.step_wait()
    assert [i["episode_seed"] for i in infos] == [9, 10]  # each env's next seed, none replayed


def test_pixel_checkpoints_and_bad_settings_are_refused_in_one_line():
    with pytest.raises(ValueError, match="minutes and env_steps"):
        DSRLArgs(checkpoint="x", out="y", minutes=0)
    policy = tiny_policy()
    policy.cfg = policy.cfg.replace(obs_mode="pixels")
    with pytest.raises(ValueError, match="low-dim"):
        SteerVecEnv(policy, None, 1)


class Bandit(gym.Env):
    """One chunk per episode from a fixed observation; the reward is how far right the chunk lies."""

    def __init__(self, policy, obs: dict):
        self.policy, self.obs = policy, raw_obs(obs)
        tokens, _ = policy.observation_inputs(torch.as_tensor(self.obs["observation"]))
        self.flat = noise_observation(tokens).numpy()[0]
        self.observation_space = spaces.Box(-5, 5, self.flat.shape, np.float32)
        H, Da = policy.cfg.horizon, policy.cfg.action_dim
        self.action_space = spaces.Box(-1.5, 1.5, (H * Da,), np.float32)

    def mean_x(self, noise) -> float:
        shape = (1, self.policy.cfg.horizon, self.policy.cfg.action_dim)
        return float(steered_chunks(self.policy, self.obs, torch.as_tensor(noise, dtype=torch.float32).view(shape))[0, :, 0].mean())

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.flat, {}

    def step(self, action):
        return self.flat, self.mean_x(action) / 512.0, True, False, {}


def test_sac_over_the_noise_moves_the_chunks_toward_higher_reward_on_a_bandit():
    from stable_baselines3 import SAC

    policy = tiny_policy()
    obs, _ = ChunkEnv(policy).reset(seed=0)
    env = Bandit(policy, obs)
    rng = np.random.default_rng(0)
    unsteered = np.mean([env.mean_x(rng.uniform(-1.5, 1.5, env.action_space.shape)) for _ in range(32)])
    sac = SAC("MlpPolicy", env, learning_starts=64, batch_size=64, learning_rate=3e-3, gamma=0.0, seed=0,
              policy_kwargs={"net_arch": [64, 64]}, device="cpu")
    sac.learn(400)
    steer(policy, sac)
    tokens, _ = policy.observation_inputs(torch.as_tensor(env.obs["observation"]))
    steered = env.mean_x(policy.initial_noise(tokens))
    assert steered > unsteered + 20.0  # px, on a 512-wide table
