"""PushT-M's goal frame: the env's frame="goal" option, and a policy trained in it from table-frame data."""

import gymnasium as gym
import numpy as np
import pytest

import hgar_env
from hgar_env import pusht_geometry as geom
from hgar_env.data import dataset
from hgar_env.data.collect import collect
from hgar_env.pusht import GOAL_POSE
from hgar_env.pusht_m import from_goal_frame, keypoints_in_goal_frame, to_goal_frame
from hgar_policy.data import actions, lowdim_obs
from hgar_policy.evaluation.evaluate import evaluate
from hgar_policy.policy import HGARPolicy
from hgar_policy.train import TrainArgs, train


def test_the_goal_frame_puts_the_goal_on_pusht_s_and_maps_back_exactly():
    rng = np.random.default_rng(0)
    goal = (200.0, 300.0, 1.0)
    goal_kp = np.array(geom.keypoints(goal))
    np.testing.assert_allclose(to_goal_frame(goal_kp, goal), np.array(geom.keypoints(GOAL_POSE)), atol=1e-9)
    points = rng.uniform(0, 512, (7, 2))
    np.testing.assert_allclose(from_goal_frame(to_goal_frame(points, goal), goal), points, atol=1e-9)
    goals = np.column_stack([rng.uniform(156, 356, 7), rng.uniform(156, 356, 7), rng.uniform(0, 6.28, 7)])
    one_by_one = np.stack([to_goal_frame(p, g) for p, g in zip(points, goals)])
    np.testing.assert_allclose(to_goal_frame(points, goals), one_by_one)  # one goal per row
    # a rigid map: distances are kept
    d = lambda a: np.linalg.norm(a[0] - a[1])  # noqa: E731
    assert d(to_goal_frame(points[:2], goal)) == pytest.approx(d(points[:2]))


@pytest.mark.parametrize("obs_type", ["state", "keypoints"])
def test_an_episode_in_the_goal_frame_is_the_table_frame_episode_mapped(obs_type):
    table = gym.make("HGAR-PushT-M-v0", obs_type=obs_type)
    goal_env = gym.make("HGAR-PushT-M-v0", obs_type=obs_type, frame="goal")
    t_obs, t_info = table.reset(seed=5)
    g_obs, g_info = goal_env.reset(seed=5)
    assert g_obs in goal_env.observation_space
    rng = np.random.default_rng(1)
    for _ in range(40):
        target = rng.uniform(0, 512, 2)
        in_frame = to_goal_frame(target, t_info["goal_pose"])
        t_obs, t_r, *_, t_info = table.step(target.astype(np.float32))
        g_obs, g_r, *_, g_info = goal_env.step(in_frame)
        assert g_obs in goal_env.observation_space
    # info and rewards stay in the table frame; the observation is the table one, mapped
    np.testing.assert_allclose(g_info["block_pose"], t_info["block_pose"], atol=1e-6)
    assert g_r == pytest.approx(t_r, abs=1e-9)
    if obs_type == "keypoints":
        np.testing.assert_allclose(g_obs, keypoints_in_goal_frame(t_obs, t_info["goal_pose"]), atol=1e-6)
        np.testing.assert_allclose(g_obs[20:], np.array(geom.keypoints(GOAL_POSE)).ravel())
    else:
        np.testing.assert_allclose(g_obs[:2], to_goal_frame(t_obs[:2], t_info["goal_pose"]), atol=1e-6)
        np.testing.assert_allclose(g_obs[5:], GOAL_POSE)


def test_image_observations_and_unknown_frames_are_refused_in_one_line():
    with pytest.raises(ValueError, match="images, which stay in the table frame"):
        gym.make("HGAR-PushT-M-v0", obs_type="pixels_agent_pos", frame="goal")
    with pytest.raises(ValueError, match="unknown frame 'world'"):
        gym.make("HGAR-PushT-M-v0", frame="world")
    with pytest.raises(ValueError, match="--goal-frame is for --obs-mode lowdim on pusht-m"):
        TrainArgs(task="pusht", data="x", goal_frame=True)


def test_a_policy_trained_in_the_goal_frame_sees_what_its_env_gives_and_is_evaluated_in_it(tmp_path):
    data = tmp_path / "m.zarr"
    collect("pusht-m", 2, data, progress=False)
    demos = dataset.load(data)
    # the dataset's table-frame arrays, mapped, are what the goal-frame env gives along the same episode
    env = gym.make("HGAR-PushT-M-v0", obs_type="keypoints", frame="goal")
    seed = int(demos.meta["episode_seeds"][0])
    obs, _ = env.reset(seed=seed)
    n = int(demos.episode_ends[0])
    episode = {k: v[:n] for k, v in demos.data.items()}
    want_obs, want_act = lowdim_obs(episode, "goal"), actions(episode, "goal")
    for t in range(5):
        np.testing.assert_allclose(obs, want_obs[t], atol=1e-6)
        obs, *_ = env.step(want_act[t])
    np.testing.assert_allclose(from_goal_frame(want_act, episode["goal_state"]), episode["action"], atol=1e-3)

    train(TrainArgs(task="pusht-m", data=str(data), out=str(tmp_path / "run"), steps=2, batch_size=4, warmup=1,
                    val_every=2, progress=False, goal_frame=True))
    policy = HGARPolicy.from_pretrained(tmp_path / "run" / "checkpoint")
    assert policy.cfg.env_kwargs == {"frame": "goal"}
    lo, hi = policy.normalizer.stats["obs"]
    assert np.allclose(lo[20:].numpy(), hi[20:].numpy())  # the goal part is a constant in this frame
    res = evaluate(policy, episodes=1, videos=0, progress=False, max_episode_steps=16)
    assert res["env_kwargs"] == {"frame": "goal"} and res["metrics"]["episodes"] == 1
    assert hgar_env.env_id("pusht-m") == res["env_id"]


def test_the_config_carries_what_the_env_must_be_made_with():
    from hgar_policy.train import _env_kwargs

    pixels = {"img": np.zeros((1, 64, 64, 3), np.uint8)}
    assert _env_kwargs(TrainArgs(task="pusht", data="x", obs_mode="pixels"), "HGAR-PushT-v0", pixels) == \
        {"observation_width": 64, "observation_height": 64}
    assert _env_kwargs(TrainArgs(task="aloha-mouse", data="x", obs_mode="pixels"), "HGAR-AlohaMouse-v0", pixels) == \
        {"image_size": 64}
    assert _env_kwargs(TrainArgs(task="pusht-m", data="x", goal_frame=True), "HGAR-PushT-M-v0", {}) == {"frame": "goal"}
    assert _env_kwargs(TrainArgs(task="pusht", data="x"), "HGAR-PushT-v0", {}) == {}


def test_low_dim_pusht_m_trains_in_the_goal_frame_unless_told_otherwise():
    assert TrainArgs(task="pusht-m", data="m.zarr").goal_frame is True
    assert TrainArgs(task="pusht-m", data="m.zarr", goal_frame=False).goal_frame is False
    assert TrainArgs(task="pusht", data="p.zarr").goal_frame is False  # nothing to map
    assert TrainArgs(task="pusht-m", data="m.zarr", obs_mode="pixels").goal_frame is False  # images stay
    with pytest.raises(ValueError, match="--goal-frame is for --obs-mode lowdim on pusht-m"):
        TrainArgs(task="pusht", data="p.zarr", goal_frame=True)
