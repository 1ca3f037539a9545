"""The scripted PushT expert and ``hgar collect``: success, exact replay, resume after Ctrl-C."""

import re

import gymnasium as gym
import numpy as np
import pytest

import hgar_env
from hgar_app import cli
from hgar_env.data import collect, dataset


@pytest.mark.parametrize("env_id, seeds", [("HGAR-PushT-v0", [0, 1, 2]), ("HGAR-PushT-M-v0", [0, 1])])
def test_expert_succeeds_and_is_deterministic(env_id, seeds):
    env = gym.make(env_id)
    expert = hgar_env.make_expert(env_id)
    for seed in seeds:
        runs = []
        for _ in range(2):
            arrays, summary = collect.record_episode(gym.make(env_id, obs_type="pixels_agent_pos"), expert, seed)
            runs.append(arrays["action"])
        assert summary["success"] and summary["length"] < 300
        np.testing.assert_array_equal(runs[0], runs[1])
        # the demonstration replays exactly: same seed, same actions, same states
        obs, _ = env.reset(seed=seed)
        for t, action in enumerate(arrays["action"]):
            np.testing.assert_allclose(obs[:5], arrays["state"][t], atol=1e-9)
            obs, reward, terminated, truncated, info = env.step(action)
            assert reward == arrays["reward"][t]
        assert terminated and info["is_success"]


def test_collect_cli_writes_a_documented_dataset(tmp_path, capsys):
    out = tmp_path / "pusht_m.zarr"
    assert cli.main(["collect", "--task", "pusht-m", "--episodes", "2", "--out", str(out), "--no-progress"]) == 0
    demos = dataset.load(out)
    assert demos.n_episodes == 2 and demos.attrs["env_id"] == "HGAR-PushT-M-v0"
    assert demos.attrs["env_version"] == 0
    np.testing.assert_array_equal(demos.meta["episode_seeds"], [0, 1])
    assert demos.data["img"].shape[1:] == (96, 96, 3) and demos.data["goal_state"].shape[1:] == (3,)
    assert demos.meta["episode_goal_img"].shape == (2, 96, 96, 3)
    assert "success 100.0%" in capsys.readouterr().out
    assert not (tmp_path / "pusht_m.zarr.partial").exists()
    assert cli.main(["collect", "--episodes", "1", "--out", str(out)]) == 2
    assert "exists; pass --overwrite" in capsys.readouterr().err


def test_the_report_names_the_next_free_seed_and_a_collection_from_it_pools(tmp_path, capsys):
    first, second, clash = (tmp_path / f"{n}.zarr" for n in ("first", "second", "clash"))
    assert cli.main(["collect", "--episodes", "2", "--seed-start", "3", "--out", str(first), "--no-progress"]) == 0
    report = capsys.readouterr().out
    played = int(re.search(r"expert over (\d+) episodes", report).group(1))
    assert f"seeds 3-{2 + played} played" in report
    next_seed = int(re.search(r"--seed-start (\d+) or later", report).group(1))
    assert next_seed == 3 + played
    assert cli.main(["collect", "--episodes", "1", "--seed-start", str(next_seed), "--out", str(second),
                     "--no-progress"]) == 0
    assert cli.main(["merge", "--data", str(first), str(second), "--out", str(tmp_path / "pool.zarr")]) == 0
    np.testing.assert_array_equal(dataset.load(tmp_path / "pool.zarr").meta["episode_seeds"], [3, 4, next_seed])
    assert cli.main(["collect", "--episodes", "1", "--seed-start", "4", "--out", str(clash), "--no-progress"]) == 0
    capsys.readouterr()
    assert cli.main(["merge", "--data", str(first), str(clash), "--out", str(tmp_path / "bad.zarr")]) == 2
    err = capsys.readouterr().err
    assert "seed 4: pooling would train on it twice" in err and "--seed-start" in err
    assert not (tmp_path / "bad.zarr").exists()


def test_collect_resumes_after_interrupt(tmp_path, monkeypatch):
    out = tmp_path / "d.zarr"
    played = []
    real = collect.record_episode

    def flaky(env, expert, seed, noise=None):
        played.append(seed)
        if len(played) == 3:
            raise KeyboardInterrupt
        return real(env, expert, seed, noise)

    monkeypatch.setattr(collect, "record_episode", flaky)
    with pytest.raises(KeyboardInterrupt):
        collect.collect("pusht", 3, out, progress=False)
    assert not out.exists()  # no half-written dataset
    assert len(list((tmp_path / "d.zarr.partial").glob("seed_*.npz"))) == 2
    monkeypatch.setattr(collect, "record_episode", real)
    stats = collect.collect("pusht", 3, out, progress=False)
    assert dataset.load(out).n_episodes == 3 and stats["episodes_played"] == 3
    collect.Staging(tmp_path / "e.zarr", {"env_id": "HGAR-PushT-v0"})  # an interrupted run's staging...
    with pytest.raises(ValueError, match="other settings"):  # ...is not resumed with other settings
        collect.Staging(tmp_path / "e.zarr", {"env_id": "HGAR-PushT-M-v0"})


def test_action_noise_is_time_correlated_with_the_stationary_std_it_is_given():
    space = gym.spaces.Box(-1.0, 1.0, (3,))
    noise = collect.ActionNoise(space, scale=0.01, steps=10, seed=0)
    draws = np.array([noise(np.zeros(3)) for _ in range(40000)])  # (T, 3): the noise itself
    np.testing.assert_allclose(draws.std(0), 0.02, rtol=0.08)  # 0.01 of the range 2
    lag1 = np.mean([np.corrcoef(draws[:-1, i], draws[1:, i])[0, 1] for i in range(3)])
    assert abs(lag1 - np.exp(-1 / 10)) < 0.01
    clipped = collect.ActionNoise(space, scale=0.5, steps=10, seed=0)
    assert all(space.contains(clipped(np.ones(3, np.float32))) for _ in range(100))


def test_dart_demonstrations_record_the_expert_s_actions_and_replay_with_the_same_noise(tmp_path, capsys):
    out = tmp_path / "dart.zarr"
    assert cli.main(["collect", "--task", "pusht", "--episodes", "2", "--action-noise", "0.01", "--out", str(out),
                     "--no-progress"]) == 0
    demos = dataset.load(out)
    assert demos.attrs["action_noise"] == {"scale": 0.01, "steps": 10.0}
    clean, _ = collect.record_episode(gym.make("HGAR-PushT-v0", obs_type="pixels_agent_pos"),
                                      hgar_env.make_expert("HGAR-PushT-v0"), 0)
    env = gym.make("HGAR-PushT-v0")
    end = int(demos.episode_ends[0])
    actions, states = demos.data["action"][:end], demos.data["state"][:end]
    assert len(actions) != len(clean["action"]) or not np.allclose(states, clean["state"])  # another path
    # what the env executed is the recorded (expert's) action plus the episode's noise: a replay with it
    # gives the recorded states exactly
    executed = collect.executed_actions(actions, env.action_space, demos.attrs["action_noise"], seed=0)
    obs, _ = env.reset(seed=0)
    for t, action in enumerate(executed):
        np.testing.assert_allclose(obs[:5], states[t], atol=1e-9)
        obs, *_ = env.step(action)
    assert cli.main(["collect", "--task", "pusht", "--action-noise", "nan", "--out", str(tmp_path / "x.zarr")]) == 2
    assert "--action-noise must be 0 or more" in capsys.readouterr().err


def test_cli_rejects_unknown_task_and_command(capsys):
    assert cli.main(["collect", "--task", "pushy"]) == 2
    assert "valid: pusht, pusht-m" in capsys.readouterr().err
    assert cli.main(["fly"]) == 2
    assert "valid: quickstart, collect, pretrain, eval, compare, finetune" in capsys.readouterr().err
