"""Every example runs as a user runs it: ``python examples/NAME.py ...`` in a fresh process from the repo
root, on tiny budgets (the script's folder then comes first on sys.path, so an example named after a
package would hide it); so does every diagnostic of ``experiments/``, as ``python experiments/NAME.py``."""

import importlib.util
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).parents[1]
EXAMPLES = sorted(p.name for p in (ROOT / "examples").glob("*.py"))
EXPERIMENTS = sorted(p.name for p in (ROOT / "experiments").glob("*.py"))


def run_example(name, *args, timeout=600) -> str:
    """``python examples/NAME ...`` (or ``experiments/NAME``, where the script is a diagnostic) from the root."""
    script = f"examples/{name}" if name in EXAMPLES else f"experiments/{name}"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    done = subprocess.run([sys.executable, script, *map(str, args)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, f"python {script} failed:\n{done.stderr[-3000:]}"
    return done.stdout


@pytest.mark.parametrize("name", EXAMPLES + EXPERIMENTS)
def test_no_example_is_named_after_an_importable_module(name):
    stem = Path(name).stem
    assert stem not in ("hgar_env", "hgar_policy", "finetune", "hgar_app")
    assert importlib.util.find_spec(stem) is None, f"examples/{name} would shadow the module {stem!r}"


@pytest.mark.parametrize("name", EXAMPLES + EXPERIMENTS)
def test_every_example_answers_help(name):
    assert "usage:" in run_example(name, "--help")


def test_rollout(tmp_path):
    out = run_example("rollout.py", "--task", "pusht-m", "--seed", "3", "--out", tmp_path / "strip.png")
    assert "pusht-m seed 3:" in out and (tmp_path / "strip.png").stat().st_size > 0


def test_evaluate(tmp_path):
    out = run_example("evaluate.py", "expert", "--task", "pusht", "--episodes", "2", "--out", tmp_path / "ev")
    assert "HGAR-PushT-v0, 2 seeds from 100000: success" in out
    assert (tmp_path / "ev" / "summary.md").exists()


def test_ablations(tmp_path):
    out = run_example("ablations.py", "--ablations", "full", "bank-fifo", "--demos", "3", "--data", tmp_path / "d.zarr",
                      "--steps", "3", "--episodes", "1", "--max-steps", "20", "--out", tmp_path / "abl")
    assert "| full | HGAR-PushT-v0 | 1 from 100000 |" in out and "| bank-fifo |" in out
    cfg = json.loads((tmp_path / "abl" / "pusht" / "bank-fifo" / "checkpoint" / "config.json").read_text())
    assert cfg["bank_strategy"] == "fifo" and cfg["extra"]["ablation"] == "bank-fifo"


def tiny_checkpoint(path):
    import numpy as np
    import torch

    from hgar_policy.config import preset
    from hgar_policy.normalize import Normalizer
    from hgar_policy.policy import HGARPolicy

    cfg = preset("tiny", obs_mode="lowdim", width=32, depth=1, heads=2, head_width=32, head_depth=1, sample_steps=2,
                 bank_size=4, instructions=("push",))
    stats = {"action": np.array([[0.0, 0.0], [512.0, 512.0]]), "agent_pos": np.array([[0.0, 0.0], [512.0, 512.0]]),
             "obs": np.stack([np.zeros(20), np.full(20, 512.0)])}
    torch.manual_seed(0)
    return HGARPolicy(cfg, Normalizer.fit(stats)).save_pretrained(path)


def test_pretrain_and_its_rerun_continues(tmp_path):
    out = run_example("pretrain.py", "--demos", "2", "--steps", "2", "--out", tmp_path / "pre")
    assert "pretrained 2 steps" in out and (tmp_path / "pre" / "checkpoint" / "config.json").exists()
    assert "pretrained 3 steps" in run_example("pretrain.py", "--demos", "2", "--steps", "3", "--out", tmp_path / "pre")


def test_dppo_finetune(tmp_path):
    ckpt = tiny_checkpoint(tmp_path / "ckpt")
    out = run_example("dppo_finetune.py", ckpt, "--iterations", "1", "--frames-per-batch", "8", "--episodes", "1",
                      "--max-steps", "16", "--out", tmp_path / "ft")
    assert "before: HGAR-PushT-v0, 1 seed from 100000" in out and "after:  HGAR-PushT-v0" in out


def test_sb3_residual(tmp_path):
    ckpt = tiny_checkpoint(tmp_path / "ckpt")
    out = run_example("sb3_residual.py", ckpt, "--steps", "64", "--n-steps", "64", "--episodes", "1", "--max-steps", "16")
    assert "after 64 PPO steps" in out


def test_sb3_ppo_pusht():
    out = run_example("sb3_ppo_pusht.py", "--steps", "64", "--episodes", "1", "--max-steps", "16")
    assert "PPO on HGAR-PushT-v0 (state), 64 steps: mean score" in out


def test_torchrl_rollout(tmp_path):
    ckpt = tiny_checkpoint(tmp_path / "ckpt")
    assert "torchrl rollout of 12 steps on HGAR-PushT-v0" in run_example("torchrl_rollout.py", ckpt, "--steps", "12")


def test_aloha_expert_video(tmp_path):
    out = run_example("aloha_expert_video.py", "--tasks", "aloha-mouse", "--size", "32", "--frames", "3", "--max-steps",
                      "30", "--gif", "--out", tmp_path)
    assert "aloha-mouse seed 0: 30 steps, success False (mouse_on_pad no)" in out
    import imageio.v3 as iio

    sheet = iio.imread(tmp_path / "aloha-mouse.png")
    assert sheet.shape == (2 * 32 + 4, 3 * 32, 3) and (tmp_path / "aloha-mouse.gif").stat().st_size > 0


def test_ppo_step_size(tmp_path):
    ckpt = tiny_checkpoint(tmp_path / "ckpt")
    out = run_example("ppo_step_size.py", ckpt, "--lrs", "0", "1e-2", "--chunks", "8", "--minibatch", "4", "--epochs", "1",
                      "--ft-steps", "2")
    still, moved = [line for line in out.splitlines() if line.startswith("actor lr")]
    assert still.startswith("actor lr 0: 0% of the ratios outside the clip range after the iteration, median |ratio - 1| 0.000")
    assert "actor lr 0.01:" in moved and float(moved.split("median |ratio - 1| ")[1].split(",")[0]) > 0.01


def test_empty_bank_evaluates_the_same_seeds_with_and_without_the_bank(tmp_path):
    ckpt = tiny_checkpoint(tmp_path / "ckpt")
    out = run_example("empty_bank.py", ckpt, "--episodes", "2", "--max-steps", "16").splitlines()
    assert out[0].startswith("with the bank:      HGAR-PushT-v0, 2 seeds from 100000: success")
    assert out[1].startswith("bank kept empty:    HGAR-PushT-v0, 2 seeds from 100000: success")
    assert out[2].startswith("success, empty minus as trained, seed by seed: ") and out[3].startswith("score, empty minus")
    spec = importlib.util.spec_from_file_location("empty_bank", ROOT / "experiments" / "empty_bank.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    import torch

    bank = module.EmptyBank(2, 4, 3)
    bank.insert(torch.ones(2, 3))
    assert bank.count.tolist() == [0, 0]


def test_pick_failures_finds_every_pick_of_the_expert_placed():
    out = run_example("pick_failures.py", "expert", "--task", "aloha-placement", "--episodes", "1")
    assert out.splitlines()[0].startswith("seed 100000: cube_in_plate: placed (reached at step ")
    assert "cube_in_plate (seeds 100000-100000): never reached 0, reached, not lifted 0, lifted, not placed 0, placed 1" in out
    assert "toy_in_bowl (seeds 100000-100000): never reached 0, reached, not lifted 0, lifted, not placed 0, placed 1" in out
    out = run_example("pick_failures.py", "expert", "--task", "aloha-mouse", "--episodes", "3")
    assert "mouse_on_pad (seeds 100000-100002): never reached 0, reached, not lifted 0, lifted, not placed 0, placed 3" in out
    # the expert goes down where the mouse lies: slopes near 1, a miss under a centimetre
    aim = re.search(r"for the mouse, against where it lay: x: slope ([\d.-]+), R² ([\d.]+); y: slope ([\d.-]+), "
                    r"R² ([\d.]+); median miss ([\d.]+) cm", out)
    assert aim, out
    slope_x, r2_x, slope_y, r2_y, miss = map(float, aim.groups())
    assert 0.8 < slope_x < 1.2 and 0.8 < slope_y < 1.2 and min(r2_x, r2_y) > 0.9 and miss < 1.0
    spec = importlib.util.spec_from_file_location("pick_failures", ROOT / "experiments" / "pick_failures.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    objects = [np.array([0.1 * i, -0.05 * i]) for i in range(5)]
    follows = module.aim_fit([(o, o + 0.01) for o in objects])  # 1 cm off in x and y, wherever the object is
    assert follows == "x: slope 1.00, R² 1.00; y: slope 1.00, R² 1.00; median miss 1.4 cm"
    class Recorder:  # stands for a pixel policy: what --freeze-frames hands it
        seen = []

        def select_action(self, obs, episode_start):
            self.seen.append(obs)
            return np.zeros(7)

    actor = module.PolicyActor(Recorder(), freeze_frames=True)
    first = {"pixels_top": np.zeros((4, 4, 3), np.uint8), "agent_pos": np.zeros(7)}
    later = {"pixels_top": np.ones((4, 4, 3), np.uint8), "agent_pos": np.ones(7)}
    actor(first, {}, True), actor(later, {}, False)
    assert (Recorder.seen[1]["pixels_top"] == 0).all() and (Recorder.seen[1]["agent_pos"] == 1).all()
    ignores = module.aim_fit([(o, np.array([0.2, 0.1]) + 0.001 * (i % 2)) for i, o in enumerate(objects)])
    assert abs(float(ignores.split()[2].rstrip(","))) < 0.05  # the same place whatever the object's x


def tiny_aloha_checkpoint(path, env_id="HGAR-AlohaPlacement-v0", lowdim_dim=21):
    import numpy as np
    import torch

    from hgar_policy.config import preset
    from hgar_policy.normalize import Normalizer
    from hgar_policy.policy import HGARPolicy

    cfg = preset("tiny", obs_mode="lowdim", width=32, depth=1, heads=2, head_width=32, head_depth=1, sample_steps=2,
                 bank_size=4, instructions=("place",), env_id=env_id, lowdim_dim=lowdim_dim, agent_pos_dim=7, action_dim=7,
                 state_keys=("agent_pos", "environment_state"))
    stats = {"action": np.stack([np.full(7, -1.0), np.ones(7)]), "agent_pos": np.stack([np.full(7, -1.0), np.ones(7)]),
             "obs": np.stack([np.full(lowdim_dim, -1.0), np.ones(lowdim_dim)])}
    torch.manual_seed(0)
    return HGARPolicy(cfg, Normalizer.fit(stats)).save_pretrained(path)


def test_bank_reset_at_stage_empties_the_bank_when_the_stage_is_done(tmp_path):
    import gymnasium as gym

    spec = importlib.util.spec_from_file_location("bank_reset_at_stage", ROOT / "experiments" / "bank_reset_at_stage.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    from hgar_policy.policy import HGARPolicy

    policy = HGARPolicy.from_pretrained(tiny_aloha_checkpoint(tmp_path / "ckpt"))
    env = gym.make("HGAR-AlohaPlacement-v0", obs_type="state", max_episode_steps=232)
    # the expert has placed the cube by step 200; the policy takes over there and empties its bank at once
    stages, emptied = module.play(policy, env, 100000, "cube_in_plate", handover=200, task="aloha-placement")
    assert stages["cube_in_plate"] and emptied == 200
    assert int(policy.loop.bank.count[0]) == 3  # the chunks executed since: steps 208, 216, 224 (8 actions each)
    stages, emptied = module.play(policy, env, 100000, "toy_in_bowl", handover=200, task="aloha-placement")
    assert emptied is None and not stages["toy_in_bowl"]
    done = subprocess.run([sys.executable, "experiments/bank_reset_at_stage.py", str(tmp_path / "ckpt"), "--stage",
                           "drawer_open"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 2
    assert "HGAR-AlohaPlacement-v0 has no stage 'drawer_open'; its stages: cube_in_plate, toy_in_bowl" in done.stderr


def test_open_loop_replays_a_dataset_s_observations_through_the_policy(tmp_path):
    from hgar_env.data.collect import collect

    collect("aloha-mouse", 1, tmp_path / "d.zarr", obs_size=32, progress=False)
    ckpt = tiny_aloha_checkpoint(tmp_path / "ckpt", "HGAR-AlohaMouse-v0", lowdim_dim=14)  # 7 joints, the mouse's pose
    out = run_example("open_loop.py", ckpt, tmp_path / "d.zarr", "--steps", "16")
    head, tail = out.splitlines()[0].split("per chunk ")
    per_chunk = json.loads(tail.split("; ")[0])
    assert head == "episode 0: mean |action - demonstrator's| " and len(per_chunk) == 2  # two chunks of 8
    assert all(x > 0 for x in per_chunk) and "over the 16 steps " in tail
    assert abs(float(tail.rsplit(" ", 1)[1]) - sum(per_chunk) / 2) < 1e-4  # the mean of the chunks (rounded)
    assert out == run_example("open_loop.py", ckpt, tmp_path / "d.zarr", "--steps", "16")  # seeded
    done = subprocess.run([sys.executable, "experiments/open_loop.py", str(ckpt), str(tmp_path / "d.zarr"), "--episodes",
                           "3"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 2 and "--episodes lie in 0..0" in done.stderr
    closed = run_example("open_loop.py", ckpt, tmp_path / "d.zarr", "--steps", "16", "--closed-loop")
    head, tail = closed.splitlines()[0].split("per chunk ")
    per_chunk, largest, outcome = tail.split("; ")
    per_chunk = json.loads(per_chunk)
    assert head == "episode 0 (seed 0), closed loop: max |joint - demonstrator's| " and len(per_chunk) == 2
    assert min(per_chunk) > 0 and float(largest.split()[1]) == pytest.approx(max(per_chunk), abs=1e-4)
    assert outcome.startswith("no success in 16 steps (the demonstration's ")
    assert closed == run_example("open_loop.py", ckpt, tmp_path / "d.zarr", "--steps", "16", "--closed-loop")  # seeded
    both = run_example("open_loop.py", ckpt, tmp_path / "d.zarr", "--steps", "24", "--twin")
    head, joints, actions = both.splitlines()[0].split("[")
    joints, actions = json.loads("[" + joints.split("]")[0] + "]"), json.loads("[" + actions)
    assert head == "episode 0 (seed 0), per chunk: max |joint - demonstrator's| " and len(joints) == len(actions) == 3
    assert actions[0] == 0.0 and joints[0] > 0  # the same first observation and noise: the same first chunk
    assert min(actions) >= 0 and both == run_example("open_loop.py", ckpt, tmp_path / "d.zarr", "--steps", "24", "--twin")
    done = subprocess.run([sys.executable, "experiments/open_loop.py", str(ckpt), str(tmp_path / "d.zarr"), "--twin",
                           "--closed-loop"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 2 and "two modes: give one" in done.stderr


def test_closed_loop_drift_is_zero_for_the_demonstrator_s_own_actions(tmp_path):
    from hgar_env.data.collect import collect
    from hgar_env.data.dataset import load
    from hgar_policy.policy import HGARPolicy

    spec = importlib.util.spec_from_file_location("open_loop", ROOT / "experiments" / "open_loop.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    collect("aloha-mouse", 1, tmp_path / "d.zarr", obs_size=32, progress=False)
    episode = load(tmp_path / "d.zarr").episode(0)
    policy = HGARPolicy.from_pretrained(tiny_aloha_checkpoint(tmp_path / "ckpt", "HGAR-AlohaMouse-v0", lowdim_dim=14))

    class Replay:  # the policy's interface, acting as the demonstrator did
        cfg, obs_type, t = policy.cfg, policy.obs_type, 0

        def reset(self, num_envs):
            self.t = 0

        def seed_env(self, i, seed):
            pass

        def select_action(self, obs, episode_start):
            self.t += 1
            return episode["action"][self.t - 1]

    T = len(episode["action"])
    per_chunk, succeeded, played = module.drift(Replay(), episode, 0, 400)
    assert per_chunk.tolist() == [0.0] * -(-T // 8) and succeeded == played == T  # the env replays it exactly
    per_chunk, succeeded, played = module.drift(policy, episode, 0, 40)
    assert per_chunk.max() > 0 and len(per_chunk) == 5 and succeeded is None and played == 40
    with pytest.raises(ValueError, match="observation from seed 1 is not the episode.s: the dataset was collected"):
        module.drift(policy, episode, 1, 8)  # another seed's start


def test_chain_noise_floor_plays_the_named_seeds_each_repeat(tmp_path):
    ckpt = tiny_aloha_checkpoint(tmp_path / "ckpt", "HGAR-AlohaMouse-v0", lowdim_dim=14)
    out = run_example("chain_noise_floor.py", ckpt, "--floors", "0", "0.005", "--seeds", "5", "6", "--repeats", "2",
                      "--ft-steps", "1")
    # an untrained policy never puts the mouse on its pad: 2 seeds x 2 repeats, per floor
    assert out.splitlines() == ["std floor 0: 0/4 episodes succeed (seeds 5 6, 2 each)",
                                "std floor 0.005: 0/4 episodes succeed (seeds 5 6, 2 each)"]
    done = subprocess.run([sys.executable, "experiments/chain_noise_floor.py", str(ckpt), "--ft-steps", "5"], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 2 and "ft_steps must lie in [1, 2]" in done.stderr  # the tiny chain has 2 steps


@pytest.mark.parametrize("encoder", ["vae", "keypoints"])
def test_probe_positions_recovers_a_linear_position_and_scores_each_object_held_out(tmp_path, encoder):
    import numpy as np

    from hgar_env.data.collect import collect
    from hgar_policy.train import TrainArgs, train

    spec = importlib.util.spec_from_file_location("probe_positions", ROOT / "experiments" / "probe_positions.py")
    probe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(probe)
    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 12))
    y = x @ rng.normal(size=(12, 2))  # a position that is all in the features
    inner = np.arange(300) < 60
    assert probe.r2(probe.fit_ridge(x[:300], y[:300], x[300:], inner), y[300:]).min() > 0.999
    assert probe.r2(probe.fit_mlp(x[:300], y[:300], x[300:], steps=1500), y[300:]).min() > 0.9
    noise = rng.normal(size=(400, 2))  # one that is not: no better than its mean
    assert probe.r2(probe.fit_ridge(x[:300], noise[:300], x[300:], inner), noise[300:]).max() < 0.1

    collect("aloha-mouse", 5, tmp_path / "d.zarr", obs_size=32, progress=False)
    train(TrainArgs(data=str(tmp_path / "d.zarr"), task="aloha-mouse", obs_mode="pixels", out=str(tmp_path / "run"),
                    vae_steps=2, vae_batch_size=4, patch_size=2, batch_size=4, warmup=1, val_every=2, steps=2,
                    val_episodes=0.5, progress=False, encoder=encoder, keypoints=4))
    out = run_example("probe_positions.py", tmp_path / "run" / "checkpoint", tmp_path / "d.zarr", "--every", "8",
                      "--mlp-steps", "50", "--out", tmp_path / "probe.json")
    result = json.loads((tmp_path / "probe.json").read_text())
    # the mouse's position and its heading (modulo 180 degrees), not its quaternion
    assert result["objects"] == ["mouse_x", "mouse_y", "mouse_z", "mouse_cos2yaw", "mouse_sin2yaw"]
    views = ["tokens", "context"] + (["vae"] if encoder == "keypoints" else [])  # a keypoint policy: its VAE's latents too
    assert set(result["r2"]) == {f"{v}/{p}" for v in views for p in ("ridge", "mlp")}
    assert result["frames"]["test"] > 0 and result["frames"]["train"] > result["frames"]["test"]
    assert all(v <= 1 for r in result["r2"].values() for v in r.values())
    assert "| view / probe | mouse_x | mouse_y | mouse_z | mouse_cos2yaw | mouse_sin2yaw |" in out and "| tokens/ridge |" in out


def test_pooled_rows_pools_two_training_seeds_of_a_study_and_pairs_them_on_the_seeds(tmp_path):
    """``experiments/pooled_rows.py``: two smoke studies of Table 4's bank row, training seeds 0 and 1; the
    pooled figures are those of the two runs' own evaluations."""
    import re

    import numpy as np

    from hgar_app.study import StudyArgs, run

    for seed in (0, 1):
        run(StudyArgs("table4", task="pusht", budget="smoke", seed=seed, variants=("full", "iaar-no-bank"),
                      out=str(tmp_path / f"s{seed}")))
    out = run_example("pooled_rows.py", tmp_path / "s0", tmp_path / "s1", "--rows", "full", "iaar-no-bank")
    assert "2 training seeds, 2 shared evaluation seeds" in out
    scores = {}
    for row, slug in (("full", "h-gar-gos-iaar-with-the-bank"), ("iaar-no-bank", "gos-iaar-without-the-bank")):
        runs = [json.loads((tmp_path / f"s{k}" / slug / "eval" / "results.json").read_text())["episodes"] for k in (0, 1)]
        scores[row] = np.array([[e["score"] for e in r] for r in runs])
        pooled = float(re.search(rf"{row} pooled: success \d+% \(\d+%-\d+%\), score ([\d.]+)", out)[1])
        assert pooled == round(scores[row].mean(), 3)
    diff = float(re.search(r"iaar-no-bank minus full, pooled: ([-+][\d.]+)", out)[1])
    assert diff == round((scores["iaar-no-bank"] - scores["full"]).mean(), 3)


def test_candidate_spread_measures_the_candidates_against_the_chunk_s_motion(tmp_path):
    import numpy as np
    import torch
    from tensordict import TensorDict

    spec = importlib.util.spec_from_file_location("candidate_spread", ROOT / "experiments" / "candidate_spread.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    ramp = torch.linspace(0, 0.7, 8)[:, None].expand(8, 2)  # one chunk: 8 steps of 2 dims, moving 0.7
    chunk = ramp.reshape(1, 16).repeat(3, 1)
    cands = torch.stack([chunk, chunk + 0.1, chunk - 0.1], 1)  # three candidates 0.2 apart at every step
    (tmp_path / "run" / "replay").mkdir(parents=True)
    torch.save(TensorDict({"next_candidates": cands, "chunk": chunk}, batch_size=[3]), tmp_path / "run" / "replay" / "iter_0001.pt")
    s = module.spread(module.load_rows(tmp_path / "run"), action_dim=2)
    np.testing.assert_allclose(s["within_state"], [0.2, 0.2], atol=1e-6)
    np.testing.assert_allclose(s["chunk_motion"], [0.7, 0.7], atol=1e-6)
    np.testing.assert_allclose(s["across_states"], [0.0, 0.0], atol=1e-6)  # the same chunk at every state
    out = run_example("candidate_spread.py", tmp_path / "run", "--action-dim", "2")
    assert "| within_state | 0.2000 | 0.2000 |" in out


def test_heading_boundary_bins_each_episode_by_its_objects_angle_to_the_grasp_flip(tmp_path):
    import math

    import numpy as np

    spec = importlib.util.spec_from_file_location("heading_boundary", ROOT / "experiments" / "heading_boundary.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    pos = np.array([0.3, 0.3, 0.0])  # radial direction 45 degrees
    assert module.boundary_angle(math.radians(45), pos, 180.0) == pytest.approx(90.0)  # along it: far from a flip
    assert module.boundary_angle(math.radians(135), pos, 180.0) == pytest.approx(0.0)  # across it: on the flip
    assert module.boundary_angle(math.radians(-35), pos, 180.0) == pytest.approx(10.0)
    runs = {"a": {1: 1, 2: 0, 3: 0}, "b": {1: 1, 2: 1, 3: 0}}
    out = module.table(runs, {1: 5.0, 2: 5.0, 3: 90.0}, bins=(0.0, 9.0, 90.0))
    assert "| 0-9 | 1/2 | 2/2 |" in out and "| 9-90 | 0/1 | 0/1 |" in out  # the top edge counts in the last bin
    run = tmp_path / "eval"
    run.mkdir()
    (run / "results.json").write_text(json.dumps({"env_id": "HGAR-AlohaMouse-v0"}))
    (run / "episodes.csv").write_text("seed,success\n200000,1\n200001,0\n")
    out = run_example("heading_boundary.py", run)
    rows = [line for line in out.splitlines() if line[:3].strip("| ").isdigit()]
    assert len(rows) == len(module.BINS) - 1 and sum(int(r.split("|")[2].split("/")[1]) for r in rows) == 2
