"""The single-arm ALOHA tasks: API checks, determinism, pickling, vector envs, stages, bad input, experts."""

from __future__ import annotations

import os
import pickle

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import numpy as np
import pytest

import hgar_env
from hgar_env.aloha import scene
from hgar_env.aloha.base import ACTION_HIGH, ACTION_LOW

IDS = hgar_env.ALOHA_IDS
SMALL = {"image_size": 32}


def random_actions(env, n, seed=0):
    """Joint targets wandering from the start pose (uniform targets over the whole range fling the arm)."""
    rng = np.random.default_rng(seed)
    a = scene.HOME.copy()
    for _ in range(n):
        a = np.clip(a + rng.normal(0, 0.05, 7) * (ACTION_HIGH - ACTION_LOW) / 4, ACTION_LOW, ACTION_HIGH)
        yield a.astype(np.float32)


@pytest.mark.parametrize("env_id", IDS)
def test_gymnasium_and_sb3_check_env(env_id):
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make(env_id, **SMALL)
    check_env(env.unwrapped, skip_render_check=True)
    sb3_check_env(env.unwrapped, warn=False)
    env.close()


@pytest.mark.parametrize("env_id", IDS)
def test_same_seed_same_rollout_and_obs_in_space(env_id):
    runs = []
    for _ in range(2):
        env = gym.make(env_id, **SMALL, environment_state=True)
        obs, _ = env.reset(seed=7)
        trace = [obs]
        for a in random_actions(env, 15):
            obs, *_ = env.step(a)
            assert obs in env.observation_space
            trace.append(obs)
        runs.append(trace)
        env.close()
    for a, b in zip(*runs):
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
    env = gym.make(env_id, **SMALL, environment_state=True)
    other, _ = env.reset(seed=8)
    assert not np.array_equal(other["environment_state"], runs[0][0]["environment_state"])


@pytest.mark.parametrize("env_id", IDS)
def test_pickle_round_trip_continues_identically(env_id):
    env = gym.make(env_id, **SMALL, environment_state=True)
    env.reset(seed=3)
    actions = list(random_actions(env, 20))
    for a in actions[:10]:
        env.step(a)
    twin = pickle.loads(pickle.dumps(env))
    for a in actions[10:]:
        o1, r1, *_ = env.step(a)
        o2, r2, *_ = twin.step(a)
        assert r1 == r2
        for k in o1:
            np.testing.assert_array_equal(o1[k], o2[k])


def test_async_vector_env_and_torchrl_specs():
    from torchrl.envs import GymWrapper
    from torchrl.envs.utils import check_env_specs

    envs = gym.make_vec("hgar_env:HGAR-AlohaMouse-v0", num_envs=2, vectorization_mode="async", **SMALL)
    obs, info = envs.reset(seed=[0, 1])
    assert obs["pixels_top"].shape == (2, 32, 32, 3) and obs["agent_pos"].shape == (2, 7)
    obs, reward, term, trunc, info = envs.step(np.stack([scene.HOME, scene.HOME]).astype(np.float32))
    assert reward.shape == (2,) and info["stages"]["mouse_on_pad"].shape == (2,)
    envs.close()
    for env_id in IDS:
        check_env_specs(GymWrapper(gym.make(env_id, **SMALL)), seed=0)


def test_state_obs_renders_nothing_and_holds_the_object_poses():
    env = gym.make("HGAR-AlohaPlacement-v0", obs_type="state")
    obs, info = env.reset(seed=0)
    assert set(obs) == {"agent_pos", "environment_state"}
    np.testing.assert_allclose(obs["environment_state"][:7], info["objects"]["cube"], atol=1e-6)
    np.testing.assert_allclose(obs["agent_pos"], scene.HOME, atol=1e-6)
    assert env.unwrapped._renderers == {}


def test_images_have_the_asked_size_and_render_follows_render_mode():
    env = gym.make("HGAR-AlohaDrawer-v0", image_size=(24, 40), cameras=("left_wrist",), render_mode="rgb_array",
                   render_width=64, render_height=48)
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"pixels_left_wrist", "agent_pos"} and obs["pixels_left_wrist"].shape == (24, 40, 3)
    assert env.render().shape == (48, 64, 3) and env.render().std() > 5  # a real picture, not a blank
    idle = gym.make("HGAR-AlohaDrawer-v0", **SMALL)
    idle.reset(seed=0)
    assert idle.render() is None


def test_bad_input_is_clipped_reported_or_refused():
    env = gym.make("HGAR-AlohaMouse-v0", **SMALL)
    env.reset(seed=0)
    a = scene.HOME.astype(np.float32).copy()
    _, _, _, _, info = env.step(a)
    assert not info["action_clipped"]
    a[1] = 9.0  # the shoulder far past its range
    _, _, _, _, info = env.step(a)
    assert info["action_clipped"]
    assert env.unwrapped.data.ctrl[1] == pytest.approx(scene.JOINT_RANGES[1, 1])
    a[1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        env.step(a)
    with pytest.raises(ValueError, match=r"an action has shape \(7,\)"):
        env.step(np.zeros(6, np.float32))
    with pytest.raises(ValueError, match="unknown camera 'wrist'; valid: top, left_wrist"):
        gym.make("HGAR-AlohaMouse-v0", cameras=("wrist",))
    with pytest.raises(ValueError, match="unknown task 'aloha-cube'; valid: .*aloha-placement"):
        hgar_env.env_id("aloha-cube")
    with pytest.raises(ValueError, match="has no randomisation option"):
        gym.make("HGAR-AlohaMouse-v0", randomize=True)
    with pytest.raises(ValueError, match="unknown object 'duck'"):
        env.reset(seed=0, options={"object_poses": {"duck": [0, 0, 0, 1, 0, 0, 0]}})


def test_action_space_holds_the_start_pose_and_every_target_range():
    env = gym.make("HGAR-AlohaPlacement-v0", **SMALL)
    assert env.action_space.contains(scene.HOME.astype(np.float32))
    m = env.unwrapped.model
    np.testing.assert_allclose(env.action_space.low, m.actuator_ctrlrange[:, 0], atol=1e-6)
    np.testing.assert_allclose(env.action_space.high, m.actuator_ctrlrange[:, 1], atol=1e-6)


def test_physics_blow_up_truncates_and_keeps_the_obs_finite():
    env = gym.make("HGAR-AlohaMouse-v0", **SMALL)
    env.reset(seed=0)
    env.unwrapped.data.qvel[:] = 1e9
    obs, reward, terminated, truncated, info = env.step(scene.HOME.astype(np.float32))
    assert truncated and not terminated and info["physics_unstable"]
    assert obs in env.observation_space


def _put(env, body, xyz):
    env.unwrapped.data.joint(f"{body}_joint").qpos[:] = [*xyz, 1, 0, 0, 0]
    env.unwrapped.data.joint(f"{body}_joint").qvel[:] = 0


def test_placement_stages_count_in_order_and_dense_terms_add_up():
    env = gym.make("HGAR-AlohaPlacement-v0", obs_type="state", reward="dense")
    _, info = env.reset(seed=0)
    lay = info["layout"]
    hold = scene.HOME.astype(np.float32)
    _put(env, "toy", (lay["bowl_x"], lay["bowl_y"], 0.006 + lay["toy_half"]))  # the second stage first
    for _ in range(10):
        _, reward, _, _, info = env.step(hold)
    assert info["stages"] == {"cube_in_plate": False, "toy_in_bowl": False} and info["stage"] == 0
    assert reward == pytest.approx(sum(v for k, v in info.items() if k.startswith("reward_")))
    _put(env, "cube", (lay["plate_x"], lay["plate_y"], 0.008 + lay["cube_half"]))
    _, reward, terminated, _, info = env.step(hold)  # the toy already waits in the bowl: both count now
    assert info["stages"] == {"cube_in_plate": True, "toy_in_bowl": True} and info["is_success"] and terminated
    assert reward == pytest.approx(sum(v for k, v in info.items() if k.startswith("reward_")))
    assert info["reward_stage"] == 2


def test_drawer_needs_the_toy_inside_to_count_as_closed():
    env = gym.make("HGAR-AlohaDrawer-v0", obs_type="state")
    env.reset(seed=0, options={"joints": {"drawer_slide": -0.12}})
    hold = scene.HOME.astype(np.float32)
    _, reward, _, _, info = env.step(hold)
    assert info["stages"] == {"drawer_open": True, "toy_in_drawer": False, "drawer_closed": False} and reward == 1
    env.unwrapped.data.joint("drawer_slide").qpos[0] = 0.0  # closed, but the toy is still on the table
    for _ in range(5):
        _, _, _, _, info = env.step(hold)
    assert info["stage"] == 1 and not info["is_success"]


def test_mouse_counts_only_after_it_rests_on_the_pad():
    env = gym.make("HGAR-AlohaMouse-v0", obs_type="state")
    _, info = env.reset(seed=0)
    pad = env.unwrapped.data.body("pad").xpos
    _put(env, "mouse", (pad[0], pad[1], 0.003 + 0.012))
    hold = scene.HOME.astype(np.float32)
    flags = []
    for _ in range(12):
        _, _, terminated, _, info = env.step(hold)
        flags.append(info["is_success"])
    assert flags.index(True) == 9  # 10 steps at rest (0.2 s), then it counts


@pytest.mark.parametrize("env_id, seed", [("HGAR-AlohaPlacement-v0", 0), ("HGAR-AlohaDrawer-v0", 1),
                                           ("HGAR-AlohaMouse-v0", 2), ("HGAR-AlohaTowel-v0", 4)])
def test_expert_succeeds_and_its_demonstration_replays_exactly(env_id, seed):
    env = gym.make(env_id, obs_type="state")
    expert = hgar_env.make_expert(env_id)
    obs, info = env.reset(seed=seed)
    expert.reset()
    actions = []
    while True:
        actions.append(expert.act(info))
        obs, _, terminated, truncated, info = env.step(actions[-1])
        if terminated or truncated:
            break
    assert info["is_success"] and all(info["stages"].values())
    replay = gym.make(env_id, obs_type="state")
    again, _ = replay.reset(seed=seed)
    for a in actions:
        again, *_ = replay.step(a)
    np.testing.assert_array_equal(again["environment_state"], obs["environment_state"])


def test_collect_writes_a_dataset_whose_actions_replay(tmp_path):
    from hgar_env.data import dataset
    from hgar_env.data.collect import collect

    out = tmp_path / "mouse.zarr"
    stats = collect("aloha-mouse", 2, out, obs_size=32, progress=False)
    assert stats["stage_rates"] == {"mouse_on_pad": 1.0}
    demos = dataset.load(out)
    assert demos.attrs["image_keys"] == {"img": "top", "img_left_wrist": "left_wrist"}
    assert demos.data["img"].shape[1:] == (32, 32, 3) and demos.data["state"].shape[1] == 7 + 7
    ep = demos.episode(0)
    env = gym.make("HGAR-AlohaMouse-v0", obs_type="state")
    obs, info = env.reset(seed=int(demos.meta["episode_seeds"][0]))
    np.testing.assert_array_equal(np.concatenate([obs["agent_pos"], obs["environment_state"]]), ep["state"][0])
    for a in ep["action"]:
        obs, reward, terminated, truncated, info = env.step(a)
    assert terminated and info["is_success"]


def test_towel_counts_a_fold_only_after_the_edge_was_lifted_and_let_go():
    from hgar_env.aloha import towel

    env = gym.make("HGAR-AlohaTowel-v0", obs_type="state")
    env.reset(seed=0)
    u = env.unwrapped
    nx, ny = towel.COUNT
    grid = np.arange(nx * ny).reshape(nx, ny)
    hold = scene.HOME.astype(np.float32)

    def set_vertices(pos):
        for adr, p, rest in zip(u._vqadr, pos, u._rest):
            u.data.qpos[adr: adr + 3] = p - rest
        u.data.qvel[:] = 0

    flat = u.vertices().copy()
    folded = flat.copy()
    for j in range(ny // 2 + 1, ny):  # the left half laid over the right half, one layer up
        folded[grid[:, j]] = flat[grid[:, ny - 1 - j]] + [0, 0, 2 * towel.RADIUS]
    set_vertices(folded)
    for _ in range(15):
        _, _, terminated, _, info = env.step(hold)
    assert info["stage"] == 0 and not terminated  # folded, but the edge was never lifted
    lifted = folded.copy()
    lifted[grid[:, -1], 2] = 0.05
    set_vertices(lifted)
    _, _, _, _, info = env.step(hold)
    assert info["stages"] == {"edge_lifted": True, "towel_folded": False}
    set_vertices(folded)
    steps = 0
    while not info["is_success"] and steps < 40:
        _, _, terminated, _, info = env.step(hold)
        steps += 1
    assert info["is_success"] and terminated and towel.STABLE_STEPS <= steps < 40
