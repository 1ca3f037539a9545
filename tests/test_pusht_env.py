"""HGAR-PushT-v0 and HGAR-PushT-M-v0: API conformance, determinism, geometry and the peers' defects."""

import math
import pickle

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import hgar_env
from hgar_env import pusht_geometry as geom
from hgar_env.pusht import OBS_TYPES, PushTEnv

IDS = ["HGAR-PushT-v0", "HGAR-PushT-M-v0"]


def rollout(env, seed, steps=60, action_seed=0):
    rng = np.random.default_rng(action_seed)
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(rng.uniform(0, 512, 2).astype(np.float32))
        out.append((obs, reward, info["coverage"]))
        if terminated or truncated:
            break
    return out


def assert_same(a, b):
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            assert_same(a[k], b[k])
    elif isinstance(a, (tuple, list)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            assert_same(x, y)
    else:
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("env_id", IDS)
@pytest.mark.parametrize("obs_type", OBS_TYPES)
def test_gymnasium_and_sb3_check_env(env_id, obs_type):
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make(env_id, obs_type=obs_type, render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)
    sb3_check_env(gym.make(env_id, obs_type=obs_type), warn=False)


@pytest.mark.parametrize("env_id", IDS)
@pytest.mark.parametrize("obs_type", ("state", "keypoints"))
def test_reset_obs_in_space_when_the_t_starts_over_a_wall(env_id, obs_type):
    # The peers' reset can leave the T overlapping the bottom wall (seed 63 reaches y = 513.5 px); the
    # space must hold those observations too, for every seed, not only the ones check_env happens to draw.
    env = gym.make(env_id, obs_type=obs_type).unwrapped
    over_wall = 0
    for seed in range(400):
        obs, info = env.reset(seed=seed)
        assert obs in env.observation_space, seed
        x, y, a = info["block_pose"]
        over_wall += geom.wall_penetration(x, y, a, 7.0, 504.0) > 0
    assert over_wall > 0  # the case did occur


@pytest.mark.parametrize("env_id", IDS)
@pytest.mark.parametrize("obs_type", OBS_TYPES)
def test_same_seed_same_rollout_and_obs_in_space(env_id, obs_type):
    env_a, env_b = gym.make(env_id, obs_type=obs_type), gym.make(env_id, obs_type=obs_type)
    a, b = rollout(env_a, seed=7), rollout(env_b, seed=7)
    assert_same(a, b)
    for item in a:
        obs = item[0] if isinstance(item, tuple) else item
        assert env_a.observation_space.contains(obs)
    c = rollout(env_a, seed=8)
    assert not np.array_equal(np.asarray(a[0] if obs_type != "pixels_agent_pos" else a[0]["agent_pos"]),
                              np.asarray(c[0] if obs_type != "pixels_agent_pos" else c[0]["agent_pos"]))


def test_namespaced_make_and_task_names():
    env = gym.make("hgar_env:HGAR-PushT-v0")
    assert env.spec.max_episode_steps == 300
    assert hgar_env.env_id("pusht") == "HGAR-PushT-v0"
    with pytest.raises(ValueError, match="valid: pusht, pusht-m"):
        hgar_env.env_id("push-t")


@pytest.mark.parametrize("env_id", IDS)
def test_pickle_round_trip_continues_exactly(env_id):
    env = gym.make(env_id, obs_type="pixels_agent_pos")
    env.reset(seed=3)
    rng = np.random.default_rng(1)
    for _ in range(15):
        env.step(rng.uniform(100, 400, 2).astype(np.float32))
    clone = pickle.loads(pickle.dumps(env))
    for _ in range(30):
        action = rng.uniform(100, 400, 2).astype(np.float32)
        assert_same(env.step(action)[:3], clone.step(action)[:3])
    assert_same(env.reset()[0], clone.reset()[0])  # the RNG travelled too


@pytest.mark.parametrize("env_id", IDS)
def test_close_frees_the_physics_space_and_reset_builds_it_again(env_id):
    # a space alive at interpreter shutdown makes pymunk's finaliser print a traceback: close() frees it now
    import gc
    import weakref

    env = gym.make(env_id)
    first = rollout(env, seed=5, steps=20)
    space = weakref.ref(env.unwrapped.space)
    env.close()
    gc.collect()
    assert space() is None and env.unwrapped.space is None
    with pytest.raises(RuntimeError, match="reset"):
        env.unwrapped.step(np.array([256.0, 256.0]))
    assert_same(rollout(env, seed=5, steps=20), first)


def test_async_vector_env_and_vector_determinism():
    envs = gym.make_vec("HGAR-PushT-M-v0", num_envs=2, vectorization_mode="async",
                        vector_kwargs={"context": "spawn"}, obs_type="state")
    obs, _ = envs.reset(seed=[11, 12])
    assert obs.shape == (2, 8)
    assert not np.allclose(obs[0, 5:], obs[1, 5:])  # each worker draws its own goal
    single = gym.make("HGAR-PushT-M-v0", obs_type="state")
    np.testing.assert_array_equal(obs[1], single.reset(seed=12)[0])
    obs, reward, terminated, truncated, info = envs.step(np.full((2, 2), 250, np.float32))
    assert reward.shape == (2,) and "coverage" in info
    envs.close()


@pytest.mark.parametrize("env_id", IDS)
def test_torchrl_wrappers_pass_check_env_specs(env_id):
    from torchrl.envs import GymEnv, GymWrapper
    from torchrl.envs.utils import check_env_specs

    for obs_type in OBS_TYPES:
        check_env_specs(GymWrapper(gym.make(env_id, obs_type=obs_type)), seed=0)
    env = GymEnv(env_id, obs_type="pixels_agent_pos")
    check_env_specs(env, seed=0)
    rollout = env.rollout(5)
    assert rollout["next", "pixels"].shape[-3:] == (96, 96, 3)


def shapely_coverage(block, goal):
    sg = pytest.importorskip("shapely.geometry")

    def t(pose):
        return sg.MultiPolygon([sg.Polygon(geom.to_world(pose, geom.BAR)), sg.Polygon(geom.to_world(pose, geom.STEM))])

    g = t(goal)
    return g.intersection(t(block)).area / g.area


def test_coverage_matches_shapely_on_random_states():
    rng = np.random.default_rng(0)
    goal = (256.0, 256.0, math.pi / 4)
    values = []
    for i in range(400):
        if i % 2:  # near the goal, where coverage is large
            pose = (256 + rng.normal(0, 15), 256 + rng.normal(0, 15), math.pi / 4 + rng.normal(0, 0.3))
        else:
            pose = (rng.uniform(50, 450), rng.uniform(50, 450), rng.uniform(-math.pi, math.pi))
        ours, ref = geom.coverage(pose, goal), shapely_coverage(pose, goal)
        assert abs(ours - ref) < 0.002
        values.append(ours)
    assert max(values) > 0.9 and min(values) == 0.0
    assert geom.coverage(goal, goal) == pytest.approx(1.0, abs=1e-12)


def test_reward_terms_add_up_and_success_terminates():
    env = gym.make("HGAR-PushT-v0", success_threshold=0.9)
    goal = env.unwrapped.goal_pose
    # start with the T exactly on the goal, agent far away: the first step succeeds
    obs, info = env.reset(options={"reset_to_state": [60, 60, *goal]})
    obs, reward, terminated, truncated, info = env.step(np.array([60, 60], np.float32))
    assert info["coverage"] == pytest.approx(1.0, abs=1e-9)
    assert reward == info["reward_coverage"] == 1.0
    assert terminated and info["is_success"] and not truncated
    env.reset(options={"reset_to_state": [60, 60, 300, 300, 0.0]})
    _, reward, terminated, _, info = env.step(np.array([60, 60], np.float32))
    assert reward == pytest.approx(min(info["coverage"] / 0.9, 1.0)) and not terminated


def test_reset_to_state_is_exact():
    env = gym.make("HGAR-PushT-v0")
    state = [100.5, 200.25, 300.0, 250.0, 1.25]
    obs, info = env.reset(options={"reset_to_state": state})
    np.testing.assert_allclose(obs, state, atol=1e-9)
    np.testing.assert_allclose(info["block_pose"], state[2:], atol=1e-9)


def test_time_limit_truncates_at_300():
    env = gym.make("HGAR-PushT-v0")
    env.reset(options={"reset_to_state": [60, 60, 300, 300, 0.0]})
    for t in range(300):
        _, _, terminated, truncated, _ = env.step(np.array([60, 60], np.float32))
        assert not terminated and truncated == (t == 299)


def test_bad_actions_and_arguments_raise_clear_errors():
    env = gym.make("HGAR-PushT-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 1.0]))
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="valid: state, keypoints, pixels, pixels_agent_pos"):
        gym.make("HGAR-PushT-v0", obs_type="rgb")
    with pytest.raises(ValueError, match="render_mode"):
        PushTEnv(render_mode="human")  # gym.make would wrap it in HumanRendering
    with pytest.raises(ValueError, match="reset_to_state"):
        env.reset(options={"reset_to_state": [1, 2, 3]})


def test_actions_are_clipped_to_the_table():
    env = gym.make("HGAR-PushT-v0")
    env.reset(options={"reset_to_state": [400, 100, 200, 300, 0.0]})
    for _ in range(30):
        obs, *_ = env.step(np.array([2000, -500], np.float32))
        assert env.observation_space.contains(obs)
    np.testing.assert_allclose(obs[:2], [512, 0], atol=1e-6)


def test_render_none_and_any_size():
    assert gym.make("HGAR-PushT-v0").unwrapped.render() is None
    env = gym.make("HGAR-PushT-v0", render_mode="rgb_array", render_width=200, render_height=120)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (120, 200, 3) and frame.dtype == np.uint8
    pix = gym.make("HGAR-PushT-v0", obs_type="pixels")
    img, _ = pix.reset(options={"reset_to_state": [100, 100, 256, 256, math.pi / 4]})
    # the block sits exactly on the goal: its colour covers the goal's centre, the agent shows in blue
    cx, cy = 256 - math.sin(math.pi / 4) * 45, 256 + math.cos(math.pi / 4) * 45  # the T's CoG
    assert tuple(img[int(cy / 512 * 96), int(cx / 512 * 96)]) == (119, 136, 153)
    assert tuple(img[48, 90]) == (255, 255, 255)
    r, c = int(100 / 512 * 96), int(100 / 512 * 96)
    assert tuple(img[r, c]) == (65, 105, 225)


def test_t_cannot_be_pushed_through_a_wall():
    """200 wall-ward pushes (the peers lose the T through the wall in 15 of 200)."""
    env = gym.make("HGAR-PushT-v0")
    rng = np.random.default_rng(0)
    worst = -np.inf
    holds = 0
    for i in range(200):
        side = i % 4
        along = rng.uniform(120, 392)
        angle = rng.uniform(-math.pi, math.pi)
        # T 100 px from the wall, agent behind it, target far beyond the wall
        if side == 0:
            start, target = [along, 250, along, 130, angle], [along, -100]
        elif side == 1:
            start, target = [along, 260, along, 382, angle], [along, 700]
        elif side == 2:
            start, target = [250, along, 130, along, angle], [-100, along]
        else:
            start, target = [262, along, 382, along, angle], [700, along]
        obs, _ = env.reset(options={"reset_to_state": start})
        for _ in range(40):
            obs, _, _, _, info = env.step(np.array(target, np.float32))
            holds += info["wall_holds"]
            assert env.observation_space.contains(obs)
            x, y, a = info["block_pose"]
            worst = max(worst, geom.wall_penetration(x, y, a, 7.0, 504.0))
    assert worst <= 2.0 + 1e-6  # never through: at most the jam tolerance
    assert holds > 0  # the squeezes did happen and were held


def test_pusht_m_goal_distribution_and_conditioning():
    env = gym.make("HGAR-PushT-M-v0", obs_type="pixels_agent_pos")
    goals = []
    for seed in range(40):
        obs, info = env.reset(seed=seed)
        x, y, a = obs["goal_state"]
        assert 156 <= x <= 356 and 156 <= y <= 356 and 0 <= a < 2 * math.pi
        assert geom.wall_penetration(x, y, a, 7.0, 504.0) < 0  # the whole goal T inside the walls
        assert info["instruction"].startswith("Push the gray T block onto the target at")
        np.testing.assert_array_equal(obs["goal_pixels"], env.unwrapped.goal_image())
        goals.append((x, y, a))
        assert info["coverage"] <= 0.95
    assert np.std(np.array(goals), axis=0).min() > 0.5
    obs, info = env.reset(options={"goal_pose": (200, 300, 1.0)})
    np.testing.assert_allclose(obs["goal_state"], (200, 300, 1.0))
    # the seeded start equals PushT's; only the goal differs
    s_m = gym.make("HGAR-PushT-M-v0").reset(seed=5)[0]
    s_t = gym.make("HGAR-PushT-v0").reset(seed=5)[0]
    np.testing.assert_array_equal(s_m[:5], s_t)


def test_block_angle_has_one_convention_in_observation_and_info():
    env = gym.make("HGAR-PushT-v0", obs_type="state")
    obs, info = env.reset(options={"reset_to_state": [100.0, 100.0, 300.0, 250.0, -1.0]})
    assert 0 <= obs[4] < 2 * math.pi and abs(obs[4] - (2 * math.pi - 1.0)) < 1e-9
    assert info["block_pose"][2] == obs[4] and 0 <= info["goal_pose"][2] < 2 * math.pi
    for _ in range(20):
        obs, _, _, _, info = env.step(np.array([300.0, 250.0], np.float32))
        assert info["block_pose"][2] == obs[4]
