"""ProcessVectorEnv: the same results as Gymnasium's SyncVectorEnv, its info codec, and its errors."""

import os
import signal

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import hgar_env  # noqa: F401
from hgar_env import vector


def assert_same_tree(a, b, path="obs"):
    if isinstance(a, dict):
        assert list(a) == list(b), path
        for k in a:
            assert_same_tree(a[k], b[k], f"{path}[{k!r}]")
        return
    a, b = np.asarray(a), np.asarray(b)
    assert a.dtype == b.dtype and a.shape == b.shape, (path, a.dtype, b.dtype, a.shape, b.shape)
    if a.dtype == object:
        for x, y in zip(a, b):
            assert_same_tree(x, y, path)
    else:
        np.testing.assert_array_equal(a, b, err_msg=path)


def rollout(envs, seed, steps):
    """Random actions; with autoreset DISABLED, ended envs are reset by mask, as the caller must."""
    rng = np.random.default_rng(seed)
    out = [envs.reset(seed=seed)]
    for _ in range(steps):
        out.append(envs.step(rng.uniform(0, 512, envs.action_space.shape).astype(np.float32)))
        ended = out[-1][2] | out[-1][3]
        if envs.metadata["autoreset_mode"] == AutoresetMode.DISABLED and ended.any():
            out.append(envs.reset(options={"reset_mask": ended}))
    envs.close()
    return out


@pytest.mark.parametrize("mode", list(AutoresetMode))
def test_every_step_equals_sync_vector_env_through_episode_ends(mode):
    """PushT-M's info holds floats, bools, ints, arrays and a string; 25-step episodes end in between."""
    kw = dict(num_envs=3, obs_type="state", max_episode_steps=25)
    ours = rollout(gym.make_vec("HGAR-PushT-M-v0", autoreset_mode=mode, **kw), 7, 60)
    theirs = rollout(gym.make_vec("HGAR-PushT-M-v0", vectorization_mode="sync",
                                  vector_kwargs={"autoreset_mode": mode}, **kw), 7, 60)
    assert sum(int(step[3].sum()) for step in ours if len(step) == 5) >= 3 * 2  # each env ended twice
    for t, (a, b) in enumerate(zip(ours, theirs)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            assert_same_tree(x, y, f"step {t}")


def test_dict_observations_are_copies_and_the_spaces_are_batched():
    envs = gym.make_vec("HGAR-PushT-v0", num_envs=2, obs_type="pixels_agent_pos")
    assert isinstance(envs.unwrapped, vector.ProcessVectorEnv)
    assert envs.observation_space["pixels"].shape == (2, 96, 96, 3)
    obs, _ = envs.reset(seed=0)
    before = {k: v.copy() for k, v in obs.items()}
    envs.step(np.full((2, 2), 100.0, np.float32))
    assert_same_tree(obs, before)  # the step did not write into what reset returned
    assert obs in envs.observation_space
    envs.close()


def test_reset_mask_call_attributes_and_render():
    envs = gym.make_vec("HGAR-PushT-v0", num_envs=2, obs_type="state", render_mode="rgb_array",
                        render_width=64, render_height=48)
    obs, _ = envs.reset(seed=[3, 4])
    moved, *_ = envs.step(np.array([[100, 100], [400, 400]], np.float32))
    obs2, info = envs.reset(seed=[3, 5], options={"reset_mask": np.array([True, False])})
    np.testing.assert_array_equal(obs2[0], obs[0])  # env 0 is back at its seed-3 start
    np.testing.assert_array_equal(obs2[1], moved[1])  # env 1 was left alone
    assert info["_coverage"].tolist() == [True, False]
    frames = envs.render()
    assert len(frames) == 2 and frames[0].shape == (48, 64, 3)
    assert envs.get_attr("success_threshold") == (0.95, 0.95)
    envs.set_attr("success_threshold", [0.5, 0.9])
    assert envs.get_attr("success_threshold") == (0.5, 0.9)
    envs.close()
    with pytest.raises(gym.error.ClosedEnvironmentError):
        envs.step(np.zeros((2, 2), np.float32))


def test_bad_input_and_worker_errors_are_clear():
    envs = gym.make_vec("HGAR-PushT-v0", num_envs=2, obs_type="state")
    envs.reset(seed=0)
    with pytest.raises(ValueError, match=r"actions of shape \(2, 3\), expected \(2, 2\)"):
        envs.step(np.zeros((2, 3), np.float32))
    before = [info["agent_pos"] for info in envs.call("_get_info")]
    with pytest.raises(ValueError, match=r"actions must be finite; envs \[1\] are not"):
        envs.step(np.array([[1, 2], [np.nan, 3]], np.float32))
    np.testing.assert_array_equal([info["agent_pos"] for info in envs.call("_get_info")], before)  # none stepped
    with pytest.raises(AttributeError, match="no_such_method") as caught:
        envs.call("no_such_method")
    assert "ProcessVectorEnv worker 0" in "".join(caught.value.__notes__)
    obs, *_ = envs.step(np.full((2, 2), 200.0, np.float32))  # the workers are still usable
    assert obs.shape == (2, 5)
    with pytest.raises(ValueError, match="seeds for num_envs=2"):
        envs.reset(seed=[1, 2, 3])
    with pytest.raises(ValueError, match="use the vector env's own step"):
        envs.call("step", np.zeros(2))
    stopped = gym.make_vec("HGAR-PushT-v0", num_envs=2, obs_type="state", max_episode_steps=1,
                           autoreset_mode="Disabled")
    stopped.reset(seed=0)
    stopped.step(np.zeros((2, 2), np.float32))
    with pytest.raises(RuntimeError, match="episode has ended: with autoreset_mode DISABLED, reset it"):
        stopped.step(np.zeros((2, 2), np.float32))
    stopped.close()
    os.kill(envs.unwrapped._processes[1].pid, signal.SIGKILL)
    with pytest.raises(RuntimeError, match="worker 1 died"):
        envs.step(np.full((2, 2), 200.0, np.float32))
    envs.close()


def test_spawned_workers_and_an_info_too_large_to_pack():
    """Under "spawn" every argument crosses by pickle; an info of nested dicts and int64 goes whole."""

    envs = vector.ProcessVectorEnv([_NestedInfoEnv] * 2, context="spawn", spin_s=0)
    _, info = envs.reset(seed=0)
    _, _, _, _, info = envs.step(np.zeros((2, 1), np.float32))
    assert info["nested"]["count"].tolist() == [1, 1] and info["nested"]["_count"].all()
    assert info["big"].dtype == np.int64 and info["big"].tolist() == [2 ** 60 + 1] * 2
    envs.close()


class _NestedInfoEnv(gym.Env):
    observation_space = gym.spaces.Box(-1, 1, (1,), np.float32)
    action_space = gym.spaces.Box(-1, 1, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.count = 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.count += 1
        info = {"nested": {"count": self.count}, "big": 2 ** 60 + self.count}
        return np.zeros(1, np.float32), 0.0, False, False, info


def test_info_codec_round_trips_exactly():
    info = {"f": 0.25, "b": True, "i": -7, "f32": np.float32(1.5), "a": np.arange(6, dtype=np.int32).reshape(2, 3),
            "u8": np.array([255], np.uint8), "s": "text", "o": [1, 2]}
    layout = vector._layout(info)
    numbers = np.zeros(vector.INFO_NUMBERS)
    objects = vector._pack(info, layout, numbers)
    assert objects == ["text", [1, 2]]
    back = vector._unpack(layout, numbers, objects)
    assert list(back) == list(info)
    for k in info:
        assert type(back[k]) is type(info[k]), k
        np.testing.assert_array_equal(back[k], info[k])
        assert np.asarray(back[k]).dtype == np.asarray(info[k]).dtype
    assert vector._pack({**info, "i": 2 ** 60}, layout, numbers) is None  # float64 cannot hold it
    assert vector._layout({"a": np.zeros(vector.INFO_NUMBERS + 1)}) is None
    assert vector._layout({"d": {"x": 1}}) is None
