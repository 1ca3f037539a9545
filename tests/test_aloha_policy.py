"""H-GAR on the ALOHA tasks: both observation modes train from a collected dataset, read the env's own
observations (keys and shapes as the dataset has them), and name a mismatch in one clear error."""

import csv

import gymnasium as gym
import numpy as np
import pytest

from hgar_env.data import dataset
from hgar_env.data.collect import collect
from hgar_policy.data import lowdim_obs
from hgar_policy.policy import HGARPolicy
from hgar_policy.train import TrainArgs, _chosen_cameras, train

SMALL = dict(batch_size=4, warmup=1, val_every=2, steps=2, val_episodes=0.5, progress=False)


@pytest.fixture(scope="module")
def mouse(tmp_path_factory):
    out = tmp_path_factory.mktemp("aloha") / "mouse.zarr"
    collect("aloha-mouse", 2, out, obs_size=32, progress=False)
    return out


@pytest.fixture(scope="module")
def lowdim(mouse, tmp_path_factory):
    run = tmp_path_factory.mktemp("runs") / "lowdim"
    train(TrainArgs(data=str(mouse), task="aloha-mouse", obs_mode="lowdim", out=str(run), **SMALL))
    return HGARPolicy.from_pretrained(run / "checkpoint", env_id="HGAR-AlohaMouse-v0")


def test_lowdim_policy_reads_the_envs_state_observation_as_its_dataset_stores_it(mouse, lowdim):
    demos = dataset.load(mouse)
    cfg = lowdim.cfg
    assert (cfg.action_dim, cfg.agent_pos_dim, cfg.state_keys) == (7, 7, ("agent_pos", "environment_state"))
    assert lowdim.obs_type == "state" and cfg.lowdim_dim == demos.data["state"].shape[1] == lowdim_obs(demos.data).shape[1]
    env = gym.make("HGAR-AlohaMouse-v0", obs_type=lowdim.obs_type)
    obs, _ = env.reset(seed=int(demos.meta["episode_seeds"][0]))
    # the policy's vector is the dataset's "state" row for the same step
    np.testing.assert_array_equal(lowdim._check_obs(obs), demos.episode(0)["state"][0].astype(np.float32))
    action = lowdim.select_action(obs, episode_start=True)
    assert action.shape == (7,) and np.all(np.isfinite(action))
    obs, *_ = env.step(action)
    with pytest.raises(ValueError, match="obs_type 'state'.*agent_pos, environment_state"):
        lowdim.select_action({"agent_pos": obs["agent_pos"]})
    with pytest.raises(ValueError, match="observation has 10 numbers"):
        lowdim.select_action({"agent_pos": np.zeros(7), "environment_state": np.zeros(3)})


def test_pixel_policy_reads_both_cameras_and_the_joints(mouse, tmp_path):
    run = tmp_path / "pixels"
    train(TrainArgs(data=str(mouse), task="aloha-mouse", obs_mode="pixels", out=str(run), vae_steps=2, vae_batch_size=4, patch_size=2,
                    **SMALL))
    policy = HGARPolicy.from_pretrained(run / "checkpoint", env_id="HGAR-AlohaMouse-v0")
    cfg = policy.cfg
    assert cfg.cameras == ("pixels_top", "pixels_left_wrist") and cfg.image_size == 32 and cfg.agent_pos_dim == 7
    assert cfg.tokens_per_frame == 2 * cfg.tokens_per_image
    env = gym.make("HGAR-AlohaMouse-v0", image_size=32)
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"pixels_top", "pixels_left_wrist", "agent_pos"}
    policy.keep_frames = True
    assert policy.select_action(obs, episode_start=True).shape == (7,)
    frames = policy.predicted_frames[0]  # the predicted frames show both cameras side by side
    assert frames.shape == (cfg.n_future_frames, 32, 64, 3) and frames.dtype == np.uint8
    with pytest.raises(ValueError, match="pixels_top, pixels_left_wrist, agent_pos"):
        policy.select_action({"pixels_top": obs["pixels_top"], "agent_pos": obs["agent_pos"]})
    with pytest.raises(ValueError, match=r"\(32, 32, 3\) per camera"):
        policy.select_action({**obs, "pixels_top": np.zeros((96, 96, 3), np.uint8)})


def test_a_pixel_policy_reads_only_the_cameras_it_is_given_and_its_env_renders_only_those(mouse, tmp_path):
    from hgar_policy.evaluation.evaluate import evaluate

    run = tmp_path / "top"
    train(TrainArgs(data=str(mouse), task="aloha-mouse", obs_mode="pixels", encoder="keypoints", keypoints=4, cameras=("top",),
                    out=str(run), vae_steps=2, vae_batch_size=4, patch_size=2, **SMALL))
    policy = HGARPolicy.from_pretrained(run / "checkpoint", env_id="HGAR-AlohaMouse-v0")
    assert policy.cfg.cameras == ("pixels_top",) and policy.cfg.past_tokens_per_frame == 4
    assert policy.cfg.env_kwargs == {"cameras": ["top"], "image_size": 32}
    env = gym.make("HGAR-AlohaMouse-v0", **policy.cfg.env_kwargs)
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"pixels_top", "agent_pos"}
    assert policy.select_action(obs, episode_start=True).shape == (7,)
    # an env that renders both cameras serves it too: the policy reads its own
    both, _ = gym.make("HGAR-AlohaMouse-v0", image_size=32).reset(seed=0)
    assert policy.select_action(both, episode_start=True).shape == (7,)
    res = evaluate(policy, episodes=1, seed_start=100_000, videos=0, progress=False, max_episode_steps=8)
    assert len(res["episodes"]) == 1
    same = dict(data=str(mouse), task="aloha-mouse", obs_mode="pixels", encoder="keypoints", keypoints=4, out=str(run),
                vae_steps=2, vae_batch_size=4, patch_size=2, resume=True, **{**SMALL, "steps": 3})
    assert train(TrainArgs(cameras=("top",), **same))["steps"] == 3
    with pytest.raises(ValueError, match=r"other settings \(cameras \['top'\] -> \['left_wrist'\]\)"):
        train(TrainArgs(cameras=("left_wrist",), **same))
    for bad, message in (({"cameras": ("front",)}, "front not among the dataset's cameras \\(top, left_wrist\\)"),
                         ({"cameras": ("top", "top")}, "names a camera twice"),
                         ({"cameras": ("top",), "obs_mode": "lowdim", "encoder": "vae"}, "are for --obs-mode pixels")):
        kwargs = {"obs_mode": "pixels", "encoder": "keypoints", "vae_steps": 2, "vae_batch_size": 4, "patch_size": 2, **bad}
        with pytest.raises(ValueError, match=message):
            train(TrainArgs(data=str(mouse), task="aloha-mouse", out=str(tmp_path / "bad"), **kwargs, **SMALL))
    for one_camera in (("pixels",), ("pixels", "goal_pixels")):  # PushT's, PushT-M's with its goal image
        with pytest.raises(ValueError, match="chooses among ALOHA's cameras"):
            _chosen_cameras({"cameras": one_camera}, ("pixels",))


def test_a_pushT_dataset_is_refused_for_an_aloha_task(mouse, tmp_path):
    with pytest.raises(ValueError, match="holds HGAR-AlohaMouse-v0 demonstrations, not HGAR-AlohaDrawer-v0"):
        train(TrainArgs(data=str(mouse), task="aloha-drawer", obs_mode="lowdim", out=str(tmp_path / "x"), **SMALL))


def test_eval_reports_stage_wise_completion_with_intervals(lowdim, tmp_path):
    from hgar_policy.evaluation.evaluate import evaluate, wilson

    expert = evaluate("expert", task="aloha-mouse", episodes=2, seed_start=100_000, videos=0, progress=False)
    m = expert["metrics"]
    assert m["stage_rates"] == {"mouse_on_pad": 1.0} and m["stage_ci95"]["mouse_on_pad"] == list(wilson(2, 2))
    # the step each stage was first done at: the expert's one stage is its success, which ends the episode
    steps = [e["stage_steps"]["mouse_on_pad"] for e in expert["episodes"]]
    assert steps == [e["first_success"] for e in expert["episodes"]] == [e["length"] for e in expert["episodes"]]
    assert m["stage_median_step"] == {"mouse_on_pad": float(np.median(steps))}
    out = tmp_path / "eval"
    res = evaluate(lowdim, episodes=2, seed_start=100_000, videos=0, progress=False, max_episode_steps=16, out=out)
    k = sum(e["stages"]["mouse_on_pad"] for e in res["episodes"])
    assert res["metrics"]["stage_ci95"]["mouse_on_pad"] == list(wilson(k, 2))
    assert f"| stage 1, mouse_on_pad: completed (with every earlier stage) | {k}/2" in (out / "summary.md").read_text()
    with (out / "episodes.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [r["stage_mouse_on_pad_step"] for r in rows] == [str(e["stage_steps"].get("mouse_on_pad", "")) for e in res["episodes"]]


@pytest.mark.parametrize("task", ["aloha-placement", "aloha-drawer", "aloha-towel"])
def test_every_aloha_tasks_observations_take_the_path_its_dataset_was_written_with(task, tmp_path):
    """The config that training derives from a dataset (observation_spec) reads the env's observations as
    the dataset stores them, in both modes; one expert episode per task."""
    import hgar_env
    from hgar_policy.config import preset
    from hgar_policy.data import agent_pos, fit_normalizer, observation_spec

    collect(task, 1, tmp_path / "d.zarr", obs_size=32, progress=False)
    demos = dataset.load(tmp_path / "d.zarr")
    env_id = hgar_env.env_id(task)
    for mode in ("lowdim", "pixels"):
        cfg = preset("tiny", obs_mode=mode, env_id=env_id, patch_size=2, **observation_spec(demos.data, mode))
        policy = HGARPolicy(cfg, fit_normalizer(demos, cfg))
        env = gym.make(env_id, obs_type=policy.obs_type, image_size=32)
        obs, _ = env.reset(seed=int(demos.meta["episode_seeds"][0]))
        checked = policy._check_obs(obs)
        if mode == "lowdim":
            np.testing.assert_array_equal(checked, demos.data["state"][0].astype(np.float32))
        else:
            images, joints = checked
            np.testing.assert_array_equal(images[0], demos.data["img"][0])
            np.testing.assert_array_equal(images[1], demos.data["img_left_wrist"][0])
            np.testing.assert_array_equal(joints, agent_pos(demos.data)[0])


def test_an_aloha_policy_fine_tunes_with_the_stages_as_its_progress(lowdim, tmp_path):
    import csv

    from finetune.chunk_env import ChunkEnv
    from finetune.train import FinetuneArgs, train

    env = ChunkEnv(lowdim, max_episode_steps=16)
    assert env.privileged and env.observation_space["critic_state"].shape == (7 + 7 + 1 + 1,)  # joints, mouse, stages, time
    lowdim.save_pretrained(tmp_path / "pre")
    result = train(FinetuneArgs(algo="dppo", checkpoint=str(tmp_path / "pre"), out=str(tmp_path / "ft"), iterations=1,
                                frames_per_batch=8, num_envs=2, minibatch=4, epochs=1, critic_warmup=0, eval_every=1,
                                eval_episodes=1, max_episode_steps=16, progress=False))
    assert result["stopped"] == "done" and result["env_steps"] > 0
    rows = list(csv.DictReader(open(tmp_path / "ft" / "log.csv")))
    assert rows[-1]["eval/success_rate"] != ""  # evaluated through hgar eval's code on the ALOHA env


def test_the_shaped_reward_credits_the_reach_and_sums_to_the_change_of_its_potential(mouse, lowdim):
    """The expert's demonstration replayed chunk by chunk: ``progress`` pays nothing before the mouse's one
    stage, ``shaped`` pays the arm's approach from the first chunk; each sums to Phi(end) - Phi(start) + 1."""
    from finetune.chunk_env import ChunkEnv, potential

    demos = dataset.load(mouse)
    episode, seed = demos.episode(0), int(demos.meta["episode_seeds"][0])
    Ta = lowdim.cfg.n_action_steps
    sums = {}
    for reward in ("progress", "shaped"):
        env = ChunkEnv(lowdim, reward=reward)
        _, info = env.reset(seed=seed)
        start, rewards, done, t = potential(info, reward == "shaped"), [], False, 0
        while not done:
            chunk = episode["action"][t : t + Ta]
            chunk = np.concatenate([chunk, np.repeat(chunk[-1:], Ta - len(chunk), 0)])  # past its end: hold
            _, r, terminated, truncated, info = env.step(chunk)
            rewards.append(r)
            t, done = t + Ta, terminated or truncated
        assert info["is_success"] and terminated
        assert sum(rewards) == pytest.approx(1.0 - start + 1.0, abs=1e-9)
        sums[reward] = (start, rewards)
    assert sums["progress"][0] == 0.0 and all(r == 0.0 for r in sums["progress"][1][:-1])
    start, shaped = sums["shaped"]
    assert 0.0 < start < 0.5 and sum(r > 0 for r in shaped[:-1]) > len(shaped) // 2


def test_fine_tuning_logs_each_stage_of_the_training_rollouts_and_the_evaluations(lowdim, tmp_path):
    from finetune.train import FinetuneArgs
    from finetune.train import train as finetune

    lowdim.save_pretrained(tmp_path / "pre")
    finetune(FinetuneArgs(algo="dppo", checkpoint=str(tmp_path / "pre"), out=str(tmp_path / "ft"), iterations=2, frames_per_batch=8,
                          num_envs=2, epochs=1, minibatch=4, critic_warmup=1, eval_every=2, eval_episodes=2,
                          max_episode_steps=16, progress=False))
    with open(tmp_path / "ft" / "log.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0])[-2:] == ["train/mouse_on_pad", "eval/mouse_on_pad"]
    first, last = rows[0], rows[-1]  # the evaluation before any update, then the last iteration (evaluated)
    assert first["train/mouse_on_pad"] == "" and 0.0 <= float(first["eval/mouse_on_pad"]) <= 1.0
    # the mouse's one stage is its success: the same share of the same finished episodes
    assert float(last["train/mouse_on_pad"]) == float(last["train/success_rate"])
    assert float(last["eval/mouse_on_pad"]) == float(last["eval/success_rate"])


def test_pretrain_without_task_trains_the_task_the_dataset_records(mouse, tmp_path, capsys):
    from hgar_app.cli import main as hgar

    out = tmp_path / "run"
    assert hgar(["pretrain", "--data", str(mouse), "--steps", "2", "--batch-size", "4", "--warmup", "1",
                 "--val-every", "2", "--val-episodes", "0.5", "--out", str(out), "--no-progress"]) == 0
    assert HGARPolicy.from_pretrained(out / "checkpoint").cfg.env_id == "HGAR-AlohaMouse-v0"
    assert TrainArgs(data=str(mouse)).out == "runs/pretrain/aloha-mouse-lowdim"
    # a --task that contradicts the dataset is refused in one line
    assert hgar(["pretrain", "--data", str(mouse), "--task", "pusht", "--out", str(tmp_path / "other")]) == 2
    assert "holds HGAR-AlohaMouse-v0 demonstrations, not HGAR-PushT-v0" in capsys.readouterr().err
