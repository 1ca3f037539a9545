"""What conditions the policy reaches it the same way in training and at test, for every env on its own:
PushT-M's goal through the observation, the task's one instruction through the instruction encoder."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import hgar_env
from hgar_env.data import dataset
from hgar_env.data.collect import collect
from hgar_policy.config import preset
from hgar_policy.data import TrainingData, fit_normalizer
from hgar_policy.evaluation.evaluate import evaluate
from hgar_policy.normalize import Normalizer
from hgar_policy.policy import HGARPolicy
from hgar_policy.train import TrainArgs, train


def pusht_m_policy():
    cfg = preset("tiny", obs_mode="lowdim", env_id="HGAR-PushT-M-v0", lowdim_dim=38, width=32, depth=1, heads=2,
                 head_width=32, head_depth=1, sample_steps=2, bank_size=4,
                 instructions=(hgar_env.task_instruction("pusht-m"),))
    stats = {"action": np.array([[0.0, 0.0], [512.0, 512.0]]), "agent_pos": np.array([[0.0, 0.0], [512.0, 512.0]]),
             "obs": np.stack([np.zeros(38), np.full(38, 512.0)])}
    torch.manual_seed(0)
    return HGARPolicy(cfg, Normalizer.fit(stats)).eval()


def test_every_episode_is_taught_the_instruction_every_test_episode_hears(tmp_path):
    data = tmp_path / "m.zarr"
    collect("pusht-m", 2, data, progress=False)
    demos = dataset.load(data)
    assert len(set(demos.attrs["instructions"])) == 2  # PushT-M's episode instructions name their goals
    train(TrainArgs(task="pusht-m", data=str(data), out=str(tmp_path / "run"), steps=2, batch_size=4, warmup=1,
                    val_every=2, progress=False))
    policy = HGARPolicy.from_pretrained(tmp_path / "run" / "checkpoint")
    task = hgar_env.task_instruction("pusht-m")
    assert policy.cfg.instructions == (task,) and "x=" not in task
    windows = TrainingData(demos, policy.cfg, fit_normalizer(demos, policy.cfg), np.arange(2))
    assert set(windows.batch(np.arange(len(windows)))["instruction"]) == {task}
    torch.testing.assert_close(policy.instruction_inputs(3), policy.text([task] * 3))


def test_two_goals_side_by_side_get_what_each_gets_alone():
    policy = pusht_m_policy()
    env = gym.make("HGAR-PushT-M-v0", obs_type="keypoints")
    start = [120.0, 380.0, 250.0, 250.0, 0.3]
    goals = [(200.0, 300.0, 1.0), (320.0, 180.0, 4.0)]  # goals no training episode had
    obs = [env.reset(options={"reset_to_state": start, "goal_pose": g})[0] for g in goals]
    alone = []
    for o in obs:
        policy.seed([7])
        alone.append(policy.predict_action_chunk(o))
    policy.batch_invariant = True
    policy.reset(2)
    policy.seed([7, 7])
    both = policy.select_action(np.stack(obs), episode_start=np.array([True, True]))
    for i in range(2):
        np.testing.assert_array_equal(both[i], alone[i][0])
    # the goal, in the observation, reaches the network (this untrained one saturates its actions: compare latents)
    tokens = [policy.observation_inputs(torch.as_tensor(np.stack([o, o]), dtype=torch.float32)[None])[0] for o in obs]
    latents = [policy.net.predict(t, policy.instruction_inputs(1))["action_latent"] for t in tokens]
    assert not torch.allclose(latents[0], latents[1])


@pytest.mark.parametrize("num_envs", [2])
def test_pusht_m_episodes_with_their_own_goals_do_not_depend_on_their_neighbours(num_envs):
    policy = pusht_m_policy()
    kw = dict(task="pusht-m", episodes=3, videos=0, progress=False, max_episode_steps=24)
    one = evaluate(policy, num_envs=1, **kw)["episodes"]
    many = evaluate(policy, num_envs=num_envs, **kw)["episodes"]
    assert one == many


def test_a_pixel_policy_can_read_pushT_m_goal_image_as_a_second_camera(tmp_path):
    data = tmp_path / "pm.zarr"
    collect("pusht-m", 2, data, obs_size=48, progress=False)
    run = tmp_path / "goal"
    train(TrainArgs(data=str(data), task="pusht-m", obs_mode="pixels", goal_image=True, out=str(run), steps=2,
                    batch_size=4, warmup=1, val_every=2, val_episodes=0.5, vae_steps=2, vae_batch_size=4, patch_size=3,
                    progress=False))
    policy = HGARPolicy.from_pretrained(run / "checkpoint", env_id="HGAR-PushT-M-v0")
    assert policy.cfg.cameras == ("pixels", "goal_pixels") and policy.cfg.tokens_per_frame == 2 * 4
    env = gym.make("HGAR-PushT-M-v0", obs_type="pixels_agent_pos", observation_width=48, observation_height=48)
    start = [120.0, 380.0, 250.0, 250.0, 0.3]
    obs = [env.reset(options={"reset_to_state": start, "goal_pose": g})[0] for g in ((200.0, 300.0, 1.0), (320.0, 180.0, 4.0))]
    tokens = [policy.model_inputs([[policy._check_obs(o)] * 2])[0] for o in obs]
    n = policy.cfg.tokens_per_image  # the frame's tokens differ too (it draws the goal); the goal camera's must
    assert not torch.allclose(tokens[0][:, :, n:], tokens[1][:, :, n:])
    assert policy.select_action(obs[0], episode_start=True).shape == (2,)
    with pytest.raises(ValueError, match="--goal-image is for --obs-mode pixels on pusht-m"):
        TrainArgs(data=str(data), task="pusht", obs_mode="pixels", goal_image=True)
