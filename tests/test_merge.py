"""``hgar merge``: pooled datasets hold their sources' episodes exactly, PushT's as PushT-M episodes."""

import gymnasium as gym
import numpy as np
import pytest

import hgar_env
from hgar_app.cli import main
from hgar_env.data import dataset
from hgar_env.data.collect import collect, episode_action_noise
from hgar_env.data.merge import merge
from hgar_env.pusht import GOAL_POSE
from hgar_policy.data import actions, lowdim_obs


@pytest.fixture(scope="module")
def sources(tmp_path_factory):
    root = tmp_path_factory.mktemp("merge")
    collect("pusht-m", 2, root / "m.zarr", obs_size=32, progress=False)
    collect("pusht", 2, root / "t.zarr", seed_start=5, obs_size=32, progress=False)
    return root


def test_pusht_episodes_join_pusht_m_with_pushts_goal(sources, tmp_path):
    done = merge([str(sources / "m.zarr"), str(sources / "t.zarr")], tmp_path / "p.zarr", task="pusht-m")
    m, t, p = (dataset.load(x) for x in (sources / "m.zarr", sources / "t.zarr", tmp_path / "p.zarr"))
    assert p.attrs["env_id"] == hgar_env.TASKS["pusht-m"] and done["episodes"] == 4 == p.n_episodes
    assert p.n_steps == m.n_steps + t.n_steps
    assert list(p.episode_ends) == list(m.episode_ends) + list(t.episode_ends + m.n_steps)
    assert set(p.data) == set(m.data)  # PushT lacks only goal_state, which it gains
    for key in t.data:
        np.testing.assert_array_equal(p.data[key], np.concatenate([m.data[key], t.data[key]]))
    np.testing.assert_array_equal(p.data["goal_state"][m.n_steps:], np.tile([256.0, 256.0, np.pi / 4], (t.n_steps, 1)))
    np.testing.assert_array_equal(p.meta["episode_source"], [0, 0, 1, 1])
    np.testing.assert_array_equal(p.meta["episode_seeds"], [0, 1, 5, 6])
    words = [p.attrs["instructions"][i] for i in p.meta["episode_instruction"]]
    assert words[:2] == [m.attrs["instructions"][i] for i in m.meta["episode_instruction"]]
    assert words[2] == words[3] == "Push the gray T block onto the target at x=256, y=256, rotated 45 degrees."
    assert [s["episodes"] for s in p.attrs["sources"]] == [2, 2]
    # the goal image of a PushT episode is PushT-M's for PushT's goal; in the goal frame a PushT episode is unchanged
    env = gym.make("HGAR-PushT-M-v0", observation_width=32, observation_height=32).unwrapped
    env.reset(seed=0, options={"goal_pose": GOAL_POSE})
    np.testing.assert_array_equal(p.meta["episode_goal_img"][3], env.goal_image())
    pushed = {k: v[m.n_steps:] for k, v in p.data.items()}
    np.testing.assert_allclose(lowdim_obs(pushed, "goal"), lowdim_obs(pushed), atol=1e-9)
    np.testing.assert_allclose(actions(pushed, "goal"), t.data["action"], atol=1e-4)


def test_a_pusht_episode_replays_in_pusht_m_with_pushts_goal(sources, tmp_path):
    merge([str(sources / "t.zarr"), str(sources / "m.zarr")], tmp_path / "p.zarr", task="pusht-m")
    p = dataset.load(tmp_path / "p.zarr")
    ep = p.episode(0)
    env = gym.make("HGAR-PushT-M-v0", obs_type="state")
    obs, _ = env.reset(seed=int(p.meta["episode_seeds"][0]), options={"goal_pose": tuple(ep["goal_state"][0])})
    for t, a in enumerate(ep["action"]):
        np.testing.assert_allclose(obs[:5], ep["state"][t], atol=1e-9)
        obs, *_ = env.step(a)


def test_bad_pools_are_refused(sources, tmp_path):
    with pytest.raises(ValueError, match="cannot join"):  # PushT-M's episodes have no place in a PushT dataset
        merge([str(sources / "t.zarr"), str(sources / "m.zarr")], tmp_path / "a.zarr")
    collect("pusht-m", 1, tmp_path / "again.zarr", obs_size=32, progress=False)
    with pytest.raises(ValueError, match="episode of seed 0"):
        merge([str(sources / "m.zarr"), str(tmp_path / "again.zarr")], tmp_path / "b.zarr")
    collect("pusht", 1, tmp_path / "big.zarr", seed_start=50, obs_size=48, progress=False)
    with pytest.raises(ValueError, match="obs_size"):
        merge([str(sources / "t.zarr"), str(tmp_path / "big.zarr")], tmp_path / "c.zarr")
    merge([str(sources / "m.zarr"), str(sources / "t.zarr")], tmp_path / "d.zarr", task="pusht-m")
    kept = dataset.load(tmp_path / "d.zarr").n_steps
    with pytest.raises(ValueError, match="exists; pass --overwrite"):
        merge([str(sources / "m.zarr"), str(sources / "t.zarr")], tmp_path / "d.zarr", task="pusht-m")
    assert dataset.load(tmp_path / "d.zarr").n_steps == kept


def test_cli_reports_in_one_line(sources, tmp_path, capsys):
    assert main(["merge", "--data", str(sources / "m.zarr"), "--out", str(tmp_path / "x.zarr")]) == 2
    assert "two or more" in capsys.readouterr().err
    assert main(["merge", "--data", str(sources / "m.zarr"), str(sources / "m.zarr"), "--out", str(tmp_path / "x.zarr")]) == 2
    assert "twice" in capsys.readouterr().err
    assert main(["merge", "--data", str(sources / "m.zarr"), str(sources / "t.zarr"), "--out", str(tmp_path / "x.zarr")]) == 0
    out = capsys.readouterr().out
    assert "4 episodes" in out and "hgar pretrain --task pusht-m" in out


def test_clean_and_dart_demonstrations_pool_with_each_source_s_noise_named(sources, tmp_path):
    collect("pusht", 1, tmp_path / "dart.zarr", seed_start=9, obs_size=32, progress=False, action_noise=0.01)
    merge([str(sources / "t.zarr"), str(tmp_path / "dart.zarr")], tmp_path / "p.zarr")
    pooled = dataset.load(tmp_path / "p.zarr")
    assert "action_noise" not in pooled.attrs  # the pool is neither clean nor DART
    assert [s["action_noise"] for s in pooled.attrs["sources"]] == [None, {"scale": 0.01, "steps": 10.0}]
    # each episode's noise, for a replay that draws it again (hgar_env.data.collect.executed_actions)
    clean = dataset.load(sources / "t.zarr").n_episodes
    assert episode_action_noise(pooled.attrs, pooled.meta) == [None] * clean + [{"scale": 0.01, "steps": 10.0}]
    alone = dataset.load(tmp_path / "dart.zarr")
    assert episode_action_noise(alone.attrs, alone.meta) == [{"scale": 0.01, "steps": 10.0}]
    merge([str(tmp_path / "dart.zarr")], tmp_path / "q.zarr")
    assert dataset.load(tmp_path / "q.zarr").attrs["action_noise"] == {"scale": 0.01, "steps": 10.0}
