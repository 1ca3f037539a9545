"""LeRobot: ``hgar export/import --format lerobot`` through LeRobot's own dataset code, and a LeRobot
Diffusion Policy trained by ``lerobot-train`` and evaluated by ``hgar eval --policy lerobot:DIR``.

They need the ``lerobot`` package, which lives in a venv of its own (docs/datasets.md, LeRobot;
``.ci/run`` makes one and runs this file there)."""

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hgar_env.data import dataset
from hgar_env.data.collect import collect


lerobot = pytest.importorskip("lerobot", reason="LeRobot lives in a venv of its own (docs/datasets.md, LeRobot)")
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

from hgar_env.data.export import ExportArgs  # noqa: E402
from hgar_env.data.lerobot_format import ImportArgs, export_lerobot, import_lerobot  # noqa: E402


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    root = tmp_path_factory.mktemp("demos")
    collect("pusht", 2, root / "pusht.zarr", progress=False)
    collect("aloha-mouse", 2, root / "mouse.zarr", progress=False)
    collect("pusht-m", 2, root / "pusht-m.zarr", progress=False)
    return root


def _export(src: Path, out: Path, **kw) -> LeRobotDataset:
    repo_id = export_lerobot(ExportArgs(data=str(src), format="lerobot", out=str(out), progress=False, **kw))
    return LeRobotDataset(repo_id, root=out)


def _assert_same(a: dataset.Demos, b: dataset.Demos):
    assert a.attrs == b.attrs and sorted(a.data) == sorted(b.data) and sorted(a.meta) == sorted(b.meta)
    np.testing.assert_array_equal(a.episode_ends, b.episode_ends)
    for key in a.data:
        assert a.data[key].dtype == b.data[key].dtype, key
        np.testing.assert_array_equal(a.data[key], b.data[key], err_msg=key)
    for key in a.meta:
        np.testing.assert_array_equal(a.meta[key], b.meta[key], err_msg=key)


@pytest.mark.parametrize("task, images", [("pusht", {"img": "observation.image"}),
                                          ("aloha-mouse", {"img": "observation.images.top",
                                                           "img_left_wrist": "observation.images.left_wrist"})])
def test_lerobot_reads_our_export_and_an_import_gives_our_dataset_back_exactly(collected, tmp_path, task, images):
    src = collected / ("pusht.zarr" if task == "pusht" else "mouse.zarr")
    ours = dataset.load(src)
    ds = _export(src, tmp_path / "lr", env_state=True)
    assert ds.num_episodes == 2 and ds.num_frames == ours.n_steps and ds.meta.info["codebase_version"] == "v3.0"
    aloha = task != "pusht"
    assert ds.fps == (50 if aloha else 10)
    agent = ours.data["agent_pos"] if aloha else ours.data["state"][:, :2].astype(np.float32)
    for i in (0, int(ours.episode_ends[0]), ours.n_steps - 1):  # the first frame, the second episode's, the last
        item = ds[i]
        episode = int(np.searchsorted(ours.episode_ends, i, side="right"))
        assert int(item["episode_index"]) == episode
        assert int(item["frame_index"]) == i - (int(ours.episode_ends[episode - 1]) if episode else 0)
        for mine, key in images.items():
            assert tuple(item[key].shape) == (3, 96, 96)
            np.testing.assert_array_equal(np.round(item[key].permute(1, 2, 0).numpy() * 255), ours.data[mine][i])
        np.testing.assert_array_equal(item["observation.state"].numpy(), agent[i])
        np.testing.assert_array_equal(item["observation.environment_state"].numpy(),
                                      ours.data["state"][i, agent.shape[1]:].astype(np.float32))
        np.testing.assert_array_equal(item["action"].numpy(), ours.data["action"][i])
        assert item["task"] == ours.attrs["instructions"][0]
    last = ds[ours.n_steps - 1]
    assert bool(last["next.done"]) and bool(last["next.success"]) == bool(ours.meta["episode_success"][-1])
    import_lerobot(ImportArgs(data=str(tmp_path / "lr"), out=str(tmp_path / "back.zarr"), progress=False))
    _assert_same(ours, dataset.load(tmp_path / "back.zarr"))


def test_an_export_is_atomic_and_never_overwrites_unasked(collected, tmp_path):
    out = tmp_path / "lr"
    _export(collected / "pusht.zarr", out)
    before = (out / "meta" / "info.json").read_text()
    with pytest.raises(ValueError, match="exists; pass --overwrite"):
        _export(collected / "pusht.zarr", out)
    _export(collected / "pusht.zarr", out, overwrite=True)
    assert (out / "meta" / "info.json").read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lr"]  # no temporary left beside it


def test_a_foreign_dataset_imports_for_its_task_and_a_mismatch_names_the_keys(collected, tmp_path):
    theirs = tmp_path / "theirs"
    _export(collected / "mouse.zarr", theirs, env_state=True)
    for f in (theirs / "meta").glob("hgar*"):  # what a dataset not written by us lacks
        f.unlink()
    with pytest.raises(ValueError, match="not written by hgar export: give the task"):
        import_lerobot(ImportArgs(data=str(theirs), out=str(tmp_path / "x.zarr")))
    with pytest.raises(ValueError, match=r"does not fit HGAR-PushT-v0: it needs action \[2\], observation.state \[2\], "
                                         r"observation.image; it lacks or differs in action, observation.state, "
                                         r"observation.image \(it holds observation.images.top"):
        import_lerobot(ImportArgs(data=str(theirs), out=str(tmp_path / "x.zarr"), task="pusht"))
    import_lerobot(ImportArgs(data=str(theirs), out=str(tmp_path / "m.zarr"), task="aloha-mouse"))
    ours, back = dataset.load(collected / "mouse.zarr"), dataset.load(tmp_path / "m.zarr")
    for key in ("img", "img_left_wrist", "agent_pos", "state", "action", "reward"):  # the stages are not theirs
        np.testing.assert_array_equal(back.data[key], ours.data[key], err_msg=key)
    assert list(back.meta["episode_seeds"]) == [-1, -1]  # unknown
    np.testing.assert_array_equal(back.meta["episode_success"], ours.meta["episode_success"])
    with pytest.raises(FileNotFoundError, match="not a LeRobotDataset"):
        import_lerobot(ImportArgs(data=str(tmp_path), out=str(tmp_path / "y.zarr"), task="pusht"))


def test_pusht_m_s_environment_state_holds_the_goal_pose_after_the_block_s_and_imports_back(collected, tmp_path):
    """A LeRobot policy must see PushT-M's goal: the export's environment state is the block pose, then the
    goal pose; our import gives the dataset back exactly, and a foreign one splits the goal off again."""
    ours = dataset.load(collected / "pusht-m.zarr")
    ds = _export(collected / "pusht-m.zarr", tmp_path / "lr", env_state=True)
    assert list(ds.meta.features["observation.environment_state"]["shape"]) == [6]
    for i in (0, ours.n_steps - 1):
        np.testing.assert_array_equal(ds[i]["observation.environment_state"].numpy(), np.concatenate(
            [ours.data["state"][i, 2:], ours.data["goal_state"][i]]).astype(np.float32))
    import_lerobot(ImportArgs(data=str(tmp_path / "lr"), out=str(tmp_path / "back.zarr"), progress=False))
    back = dataset.load(tmp_path / "back.zarr")
    for key in ours.data:
        np.testing.assert_array_equal(back.data[key], ours.data[key], err_msg=key)
    for f in (tmp_path / "lr" / "meta").glob("hgar*"):  # as someone else's dataset
        f.unlink()
    import_lerobot(ImportArgs(data=str(tmp_path / "lr"), out=str(tmp_path / "theirs.zarr"), task="pusht-m"))
    theirs = dataset.load(tmp_path / "theirs.zarr")
    np.testing.assert_array_equal(theirs.data["goal_state"], ours.data["goal_state"].astype(np.float32))
    np.testing.assert_array_equal(theirs.data["state"], ours.data["state"].astype(np.float32))


def test_a_foreign_pusht_dataset_without_the_block_pose_trains_pixels_and_says_what_low_dim_lacks(collected, tmp_path):
    from hgar_env.data.dataset import DatasetError
    from hgar_policy.data import observation_spec, required_arrays

    theirs = tmp_path / "theirs"  # as LeRobot's own lerobot/pusht: frames, the agent, actions, rewards
    _export(collected / "pusht.zarr", theirs)
    for f in (theirs / "meta").glob("hgar*"):
        f.unlink()
    import_lerobot(ImportArgs(data=str(theirs), out=str(tmp_path / "p.zarr"), task="pusht"))
    back, ours = dataset.load(tmp_path / "p.zarr"), dataset.load(collected / "pusht.zarr")
    assert sorted(back.data) == ["action", "img", "reward", "state"]
    np.testing.assert_array_equal(back.data["img"], ours.data["img"])
    np.testing.assert_array_equal(back.data["state"], ours.data["state"][:, :2].astype(np.float32))
    back.require(required_arrays("pixels", aloha=False, goal=False), "pixels")
    spec = observation_spec(back.data, "pixels")
    assert spec["image_size"] == 96 and spec["agent_pos_dim"] == 2 and spec["cameras"] == ("pixels",)
    with pytest.raises(DatasetError, match="lacks data/keypoint, which low-dim"):
        back.require(required_arrays("lowdim", aloha=False, goal=False), "low-dim training")


def test_a_lerobot_diffusion_policy_trained_by_lerobot_train_is_evaluated_by_hgar_eval(collected, tmp_path):
    """LeRobot's own training script, a Diffusion Policy small enough for a CPU, a few steps on our export;
    then ``hgar eval --policy lerobot:DIR``: valid metrics, and episodes that depend on their seeds alone."""
    _export(collected / "pusht.zarr", tmp_path / "lr")
    train = shutil.which("lerobot-train", path=str(Path(sys.executable).parent))
    cmd = [train, "--dataset.repo_id=hgar/pusht", f"--dataset.root={tmp_path / 'lr'}", "--policy.type=diffusion",
           "--policy.device=cpu", "--policy.push_to_hub=false", "--policy.down_dims=[32,64]",
           "--policy.diffusion_step_embed_dim=32", "--policy.num_inference_steps=4", "--steps=2", "--batch_size=4",
           "--save_freq=2", "--eval_freq=0", "--num_workers=0", "--wandb.enable=false",
           f"--output_dir={tmp_path / 'dp'}"]
    subprocess.run(cmd, check=True, capture_output=True, env={"HF_HUB_OFFLINE": "1", "PATH": "/usr/bin:/bin"})
    model = tmp_path / "dp" / "checkpoints" / "last" / "pretrained_model"
    from hgar_policy.evaluation.evaluate import evaluate

    runs = []
    for num_envs in (1, 2):
        runs.append(evaluate(f"lerobot:{model}", "pusht", episodes=2, num_envs=num_envs, max_episode_steps=12,
                             videos=0, progress=False, out=tmp_path / f"eval{num_envs}"))
    m = runs[0]["metrics"]
    assert 0 <= m["success_rate"] <= 1 and 0 <= m["score"] <= 1 and m["episodes"] == 2
    assert runs[0]["policy"]["kind"] == "lerobot:diffusion" and runs[0]["policy"]["n_action_steps"] == 8
    assert [e["length"] for e in runs[0]["episodes"]] == [12, 12] or m["success_rate"] > 0
    assert runs[0]["episodes"] == runs[1]["episodes"]  # 1 or 2 envs: the same episodes
    assert json.loads((tmp_path / "eval1" / "results.json").read_text())["metrics"] == m
    with pytest.raises(ValueError, match=r"the LeRobot policy's actions have shape \(2,\); HGAR-AlohaMouse-v0 takes \(7,\)"
                                         r"|cannot provide the LeRobot policy's inputs"):
        evaluate(f"lerobot:{model}", "aloha-mouse", episodes=1, videos=0, progress=False)
    with pytest.raises(FileNotFoundError, match="no LeRobot policy at"):
        evaluate(f"lerobot:{tmp_path}", "pusht", episodes=1, videos=0, progress=False)


def test_an_interrupted_lerobot_train_resumes_from_its_last_save_and_keeps_only_the_last(collected, tmp_path):
    """The study's Diffusion Policy stage saves as it goes: a 4-step run stopped after its save at step 2
    (made here as a 2-step run whose saved config asks for 4) goes on from step 2, not from the start."""
    from hgar_app.budgets import STUDY_BUDGETS
    from hgar_app.lerobot_run import lerobot_train

    _export(collected / "pusht.zarr", tmp_path / "lr", images=False, env_state=True)
    out, log, smoke = tmp_path / "dp", tmp_path / "dp.log", STUDY_BUDGETS["smoke"].lerobot
    lerobot_train(tmp_path / "lr", out, 2, smoke, log, log_freq=1, save_every=2)
    config = out / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    config.write_text(json.dumps({**json.loads(config.read_text()), "steps": 4}))
    lerobot_train(tmp_path / "lr", out, 4, smoke, log, log_freq=1, save_every=2)
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["000004", "last"]  # step 2's is gone
    state = json.loads((out / "checkpoints" / "last" / "training_state" / "training_step.json").read_text())
    assert state["step"] == 4
    first, resumed = log.read_text().split("Output dir:")[1:]  # the log holds both runs, one after the other
    assert [int(m) for m in re.findall(r"step:(\d+)", first)] == [1, 2]
    assert [int(m) for m in re.findall(r"step:(\d+)", resumed)] == [3, 4]  # steps 3 and 4 only


def test_table1_with_lerobot_s_diffusion_policy_row_runs_every_stage(tmp_path):
    """``hgar study table1 --lerobot-steps N``: the demonstrations exported, LeRobot's Diffusion Policy
    trained by lerobot-train on them and evaluated beside H-GAR on the same seeds (a smoke budget)."""
    from hgar_app.study import StudyArgs, run

    table = run(StudyArgs("table1", task="pusht", budget="smoke", lerobot_steps=2, out=str(tmp_path / "s")))
    text = table.read_text()
    row = next(line for line in text.splitlines() if line.startswith("| Diffusion Policy (LeRobot) |"))
    assert "`lerobot:diffusion`" in row and "Diffusion Policy-C: PushT 0.91" in row
    assert "--lerobot-steps 2" in text and "2 steps of `lerobot-train`" in text
    results = json.loads((tmp_path / "s" / "diffusion-policy-lerobot" / "eval" / "results.json").read_text())
    assert results["policy"]["kind"] == "lerobot:diffusion" and results["metrics"]["episodes"] == 2
    assert results["policy"]["inputs"] == ["observation.state", "observation.environment_state"]  # low-dim
    config = json.loads((tmp_path / "s" / "diffusion-policy-lerobot" / "lerobot-train" / "checkpoints" / "last" /
                         "pretrained_model" / "config.json").read_text())
    assert config["normalization_mapping"]["ENV"] == "MIN_MAX"  # LeRobot's default leaves the block pose raw


def test_a_curve_study_trains_lerobot_s_diffusion_policy_to_each_point_and_evaluates_each(tmp_path):
    """``hgar study table1 --lerobot-steps 4 --curve 2 4 --curve-unit steps``: LeRobot's save at step 2 is
    copied and evaluated, and so is its save at 4, its schedule's end."""
    from hgar_app.study import StudyArgs, run

    out = tmp_path / "s"
    run(StudyArgs("table1", task="pusht", budget="smoke", steps=4, lerobot_steps=4, curve=(2, 4), curve_unit="steps",
                  out=str(out)))
    rows = [r for r in json.loads((out / "curve.json").read_text()) if r["variant"] == "Diffusion Policy (LeRobot)"]
    assert [(r["point"], r["steps"]) for r in rows] == [("step2", 2), ("step4", 4)]
    assert all(r["success"] is not None and r["seconds"] > 0 for r in rows)
    assert rows[0]["seconds"] <= rows[1]["seconds"]
    slug = out / "diffusion-policy-lerobot"
    first, second = slug / "curve" / "step2", slug / "curve" / "step4"
    assert json.loads((first / "point.json").read_text())["schedule_steps"] == 4
    assert json.loads((first / "eval" / "results.json").read_text())["policy"]["kind"] == "lerobot:diffusion"
    assert (first / "pretrained_model" / "config.json").exists()  # the point's own copy of the weights
    assert (first / "pretrained_model" / "model.safetensors").read_bytes() != \
        (second / "pretrained_model" / "model.safetensors").read_bytes()
    assert sorted(p.name for p in (slug / "lerobot-train" / "checkpoints").iterdir()) == ["000004", "last"]
    assert "| Diffusion Policy (LeRobot) | step2 |" in (out / "curve.md").read_text()
    assert "| Diffusion Policy (LeRobot) | `lerobot:diffusion` |" in (out / "table.md").read_text()


def test_lerobot_s_run_stops_at_its_first_save_past_a_point_s_minutes_and_resumes_on_its_clock(collected, tmp_path):
    """A curve in minutes: LeRobot's run, whose schedule ends far beyond, stops at the first save after the
    point's seconds; the next point resumes it from its last save and counts on from that save's seconds."""
    from hgar_app.budgets import STUDY_BUDGETS
    from hgar_app.lerobot_run import SECONDS, lerobot_train_to, saved_step

    _export(collected / "pusht.zarr", tmp_path / "lr", images=False, env_state=True)
    out, log, smoke = tmp_path / "dp", tmp_path / "dp.log", STUDY_BUDGETS["smoke"].lerobot
    seconds, save = lerobot_train_to(tmp_path / "lr", out, 100000, smoke, log, seconds=1.0, save_every=1)
    step, last = int(save.name), saved_step(out)
    assert seconds >= 1.0 and 1 <= step <= last < 100000 and (save / "pretrained_model" / "config.json").exists()
    assert json.loads((out / SECONDS).read_text())[str(step)] == seconds
    later, later_save = lerobot_train_to(tmp_path / "lr", out, 100000, smoke, log, seconds=seconds + 3, save_every=1)
    assert later >= seconds + 3 and last < int(later_save.name) < 100000
    assert save.name not in {p.name for p in (out / "checkpoints").iterdir()}  # the earlier point's save is gone
    first_run, resumed = log.read_text().split("Output dir:")[1:]
    assert [int(m) for m in re.findall(r"step:(\d+)", resumed)][0] == last + 1  # from the last save on
    assert lerobot_train_to(tmp_path / "lr", out, 100000, smoke, log, seconds=later) == (later, later_save)  # reached


def test_the_train_rate_benchmark_gives_both_rates_and_the_lerobot_steps_that_match_h_gar_s(collected):
    """``benchmarks/train_rate.py``: H-GAR's and LeRobot's Diffusion Policy's training rates on the same
    demonstrations, and the Diffusion Policy steps that take as long as ``--match-steps`` H-GAR steps."""
    import os
    import re

    root = Path(__file__).resolve().parents[1]
    done = subprocess.run([sys.executable, str(root / "benchmarks" / "train_rate.py"), "--data",
                           str(collected / "pusht.zarr"), "--steps", "12", "--match-steps", "6600"],
                          capture_output=True, text=True, cwd=root, env={**os.environ, "HF_HUB_OFFLINE": "1"})
    assert done.returncode == 0, done.stderr[-2000:]
    hgar = float(re.search(r"H-GAR tiny \(low-dim, float32\) +([\d.]+) steps/s", done.stdout)[1])
    dp, loading = re.search(r"LeRobot Diffusion Policy \(64-128-256\) +([\d.]+) steps/s \((\d+)% of each step loading",
                            done.stdout).groups()
    matched = int(re.search(r"Diffusion Policy steps in the time of 6600 H-GAR steps: (\d+)", done.stdout)[1])
    assert hgar > 0 and float(dp) > 0 and 0 <= int(loading) <= 100
    expected = float(dp) * 6600 / hgar  # from the printed (rounded) rates: 1 % of slack
    assert matched % 100 == 0 and abs(matched - expected) <= 50 + 0.01 * expected
    too_few = subprocess.run([sys.executable, str(root / "benchmarks" / "train_rate.py"), "--data",
                              str(collected / "pusht.zarr"), "--steps", "5"], capture_output=True, text=True, cwd=root)
    assert too_few.returncode == 2 and "--steps must be at least 12, got 5" in too_few.stderr
