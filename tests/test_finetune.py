"""RL fine-tuning: the chunk env, exact chain log-probabilities, frozen parts, the loop end to end."""

import csv
import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from finetune.chunk_env import ChunkEnv
from finetune.dppo import ChainActor, Critic, DPPOLoss
from finetune.train import FinetuneArgs, train
from hgar_policy.config import preset
from hgar_policy.model import step_floors
from hgar_policy.normalize import Normalizer
from hgar_policy.policy import HGARPolicy


def tiny_policy(**kw):
    cfg = preset("tiny", obs_mode="lowdim", width=32, depth=1, heads=2, head_width=32, head_depth=1,
                 sample_steps=4, bank_size=4, instructions=("push",), **kw)
    stats = {"action": np.array([[0.0, 0.0], [512.0, 512.0]]), "agent_pos": np.array([[0.0, 0.0], [512.0, 512.0]]),
             "obs": np.stack([np.zeros(20), np.full(20, 512.0)])}
    torch.manual_seed(0)
    return HGARPolicy(cfg, Normalizer.fit(stats)).eval()


def obs_batch(env, seeds):
    rows = [env.reset(seed=s)[0] for s in seeds]
    return TensorDict({k: torch.as_tensor(np.stack([r[k] for r in rows])) for k in rows[0]}, [len(seeds)])


def test_chunk_env_sums_rewards_and_keeps_truncation_apart():
    import gymnasium as gym

    policy = tiny_policy()
    env = ChunkEnv(policy, reward="dense", max_episode_steps=12)
    raw = gym.make("HGAR-PushT-v0", obs_type="keypoints", max_episode_steps=12)
    obs, _ = env.reset(seed=3)
    raw.reset(seed=3)
    assert obs in env.observation_space and obs["observation"].shape == (2, 20)
    np.testing.assert_array_equal(obs["observation"][0], obs["observation"][1])  # the start repeats its first
    chunk = np.tile(np.array([300.0, 200.0], np.float32), (8, 1))
    obs, reward, terminated, truncated, info = env.step(chunk)
    want = sum(raw.step(a)[1] for a in chunk)
    assert reward == pytest.approx(want, abs=1e-12) and not (terminated or truncated)
    assert obs["bank_count"][0] == 1  # the executed chunk entered the bank
    obs, reward, terminated, truncated, info = env.step(chunk)
    assert info["executed_steps"] == 4 and truncated and not terminated  # 12-step limit inside the chunk
    obs, _ = env.reset(seed=4)
    assert obs["bank_count"][0] == 0  # emptied at the episode's start
    with pytest.raises(ValueError, match=r"a chunk has shape \(8, 2\)"):
        env.step(np.zeros((2, 8)))


def test_progress_reward_sums_to_the_change_of_potential_plus_success():
    import gymnasium as gym

    env = ChunkEnv(tiny_policy(), reward="progress", max_episode_steps=40)
    raw = gym.make("HGAR-PushT-v0", obs_type="keypoints", max_episode_steps=40)
    start = {"reset_to_state": [200.0, 300.0, 286.0, 256.0, np.pi / 4]}  # the T part-way over its goal
    _, info0 = raw.reset(seed=5, options=start)
    env.reset(seed=5, options=start)
    assert 0 < info0["reward_coverage"] < 1
    rng = np.random.default_rng(0)
    total, done, last = 0.0, False, info0
    while not done:
        bx, by, _ = last["block_pose"]  # jab at the T so that the coverage changes
        chunk = (np.array([bx, by]) + rng.uniform(-60, 60, (8, 2))).astype(np.float32)
        _, reward, terminated, truncated, _ = env.step(chunk)
        for a in chunk:  # the same actions in the raw env give the potentials
            *_, rt, rtr, last = raw.step(a)
            if rt or rtr:
                break
        total, done = total + reward, terminated or truncated
    want = last["reward_coverage"] - info0["reward_coverage"] + float(last["is_success"])
    assert total == pytest.approx(want, abs=1e-9) and want != 0.0


def test_progress_reward_needs_a_potential():
    with pytest.raises(ValueError, match="unknown reward 'bogus'"):
        ChunkEnv(tiny_policy(), reward="bogus")


def test_chunk_env_passes_torchrl_check_env_specs():
    from torchrl.envs.utils import check_env_specs

    check_env_specs(make_env_for(tiny_policy()), seed=0)


def make_env_for(policy, tmp=None):
    from torchrl.envs import GymWrapper

    return GymWrapper(ChunkEnv(policy, max_episode_steps=40))


def test_chain_log_probs_are_exact_gaussians_and_recomputed_from_the_cache():
    policy = tiny_policy()
    actor = ChainActor(policy, ft_steps=2, min_std=0.1)
    env = ChunkEnv(policy)
    td = actor(obs_batch(env, [0, 1, 2]))
    assert td["action"].shape == (3, 8, 2) and td["chain"].shape == (3, 5, 16, 2)
    assert td["sample_log_prob"].shape == (3, 2)
    # recomputed from the cached conditioning with the same weights: identical
    torch.testing.assert_close(actor.chain_log_prob(td), td["sample_log_prob"], rtol=0, atol=1e-6)
    # the last step against torch.distributions, computed here from scratch
    net = policy.net
    fine = net.iaar(td["cond_coarse"], td["cond_context"], actor._bank(td))
    t, t_prev = actor.pairs[-1]
    x_t, x_prev = td["chain"][:, -2], td["chain"][:, -1]
    eps = net.fine_head(x_t, torch.full((3,), t), fine)
    abar = net.action_schedule.alphas_cumprod[t].float()
    x0 = ((x_t - (1 - abar).sqrt() * eps) / abar.sqrt()).clamp(-1, 1)  # t_prev = -1: the mean is x0
    normal = torch.distributions.Normal(x0[:, :8], torch.full_like(x0[:, :8], 0.1))  # std floored at 0.1
    peak = normal.log_prob(x0[:, :8])
    want = torch.maximum(normal.log_prob(x_prev[:, :8]), peak - 7.0).flatten(1).mean(1)  # clamped 7 nats below
    torch.testing.assert_close(td["sample_log_prob"][:, -1], want, rtol=0, atol=1e-5)
    # a small std floor keeps the density exact (and its gradient) near the mean, far out it is clamped
    mean, std = torch.zeros(1, 8, 2), torch.full((1, 8, 2), 0.02)
    exact = torch.distributions.Normal(mean, std)
    near, far = torch.full((1, 8, 2), 0.002), torch.full((1, 8, 2), 0.2)  # 0.1 and 10 sigma
    torch.testing.assert_close(actor._logp(near, mean, std), exact.log_prob(near).mean().reshape(1))
    torch.testing.assert_close(actor._logp(far, mean, std), (exact.log_prob(mean) - 7.0).mean().reshape(1))


def test_bf16_chain_keeps_the_gaussians_in_float32():
    policy = tiny_policy()
    actor = ChainActor(policy, ft_steps=2, min_std=0.1, autocast=torch.bfloat16)
    td = actor(obs_batch(ChunkEnv(policy), [0, 1, 2]))
    for key in ("chain", "sample_log_prob", "cond_coarse", "cond_context", "action"):
        assert td[key].dtype == torch.float32 and torch.isfinite(td[key]).all(), key
    # the networks' bf16 rounding moves the recomputed log-probs a little, never the Gaussians' algebra
    torch.testing.assert_close(actor.chain_log_prob(td), td["sample_log_prob"], rtol=0, atol=0.05)


def test_a_partly_fine_tuned_chain_is_saved_as_it_was_trained(tmp_path):
    # fine-tuning the last K of S steps trains a chain whose first S - K steps run the frozen pretrained
    # refiner: the exported policy must sample that same chain, not the fine-tuned head at every step
    policy = tiny_policy()
    actor = ChainActor(policy, ft_steps=2, eta=0.0, min_std=0.0)  # no noise: the chain of step means
    with torch.no_grad():
        for p in policy.net.fine_head.parameters():
            p.add_(0.2 * torch.randn_like(p))  # as if PPO had moved it
    obs = obs_batch(ChunkEnv(policy), [0, 1, 2])
    torch.manual_seed(5)  # the same x_T for both
    td = actor(obs)
    exported = actor.export({"sample_eta": 0.0, "sample_min_std": 0.0, "sample_noise_clip": 0.0})
    assert exported.cfg.frozen_refiner_steps == 2 and exported.net.base_fine_head is not None
    tokens = exported.normalizer.normalize("obs", td["observation"].float())[:, :, None, :]
    torch.manual_seed(5)
    out = exported.net.predict(tokens, exported.text(["push"] * 3), None, bank=actor._bank(td))
    torch.testing.assert_close(out["action"], td["chain"][:, -1].clamp(-1, 1), rtol=0, atol=1e-5)
    exported.save_pretrained(tmp_path / "ft")
    loaded = HGARPolicy.from_pretrained(tmp_path / "ft")
    torch.manual_seed(5)
    again = loaded.net.predict(tokens, loaded.text(["push"] * 3), None, bank=actor._bank(td))
    torch.testing.assert_close(again["action"], out["action"], rtol=0, atol=0)
    # a checkpoint so fine-tuned keeps its frozen refiner when fine-tuned again (or resumed)
    again = ChainActor(exported, ft_steps=2)
    for a, b in zip(again.base_head.parameters(), actor.base_head.parameters()):
        assert torch.equal(a, b)
    with pytest.raises(ValueError, match="ft_steps must stay 2"):
        ChainActor(exported, ft_steps=3)


def test_without_explore_frozen_the_noise_enters_only_the_fine_tuned_steps():
    policy = tiny_policy()
    actor = ChainActor(policy, ft_steps=2, eta=0.0, min_std=0.1, explore_frozen=False)
    td = actor(obs_batch(ChunkEnv(policy), [0, 1]))
    with torch.no_grad():
        base = actor.base_iaar(td["cond_coarse"], td["cond_context"], actor._bank(td))
        chain = td["chain"]
        for k in range(4):  # S = 4: steps 0, 1 frozen and deterministic (eta 0), 2, 3 floored at 0.1
            t, t_prev = actor.pairs[k]
            head, cond = (actor.base_head, base) if k < 2 else (policy.net.fine_head, policy.net.iaar(
                td["cond_coarse"], td["cond_context"], actor._bank(td)))
            mean, std = actor._gaussian(head, cond, chain[:, k], t, t_prev, floor=k >= 2)
            gap = (chain[:, k + 1] - mean).abs().max()
            assert (gap < 1e-6) if k < 2 else (gap > 0.01 and float(std.min()) == pytest.approx(0.1)), k
    exported = actor.export(actor.sampler_config())
    assert exported.cfg.sample_floor_steps == 2 and step_floors(4, exported.cfg.sample_min_std, 2) == [0.0, 0.0, 0.1, 0.1]


def test_the_noise_free_actor_in_the_chunk_env_is_the_policys_own_closed_loop():
    # what PPO trains must be what `hgar eval` runs: same history, same memory bank, same chain
    import gymnasium as gym

    policy = tiny_policy()
    actor = ChainActor(policy, eta=0.0, min_std=0.0)  # DDIM eta 0: deterministic given x_T
    env = gym.make("HGAR-PushT-v0", obs_type="keypoints")
    obs, _ = env.reset(seed=7)
    policy.reset()
    direct = []
    for t in range(24):  # 3 chunks of 8
        if t % 8 == 0:
            torch.manual_seed(100 + t)  # the same x_T for both at each replanning
        action = policy.select_action(obs, episode_start=t == 0)
        direct.append(action)
        obs = env.step(action)[0]
    chunk_env = ChunkEnv(policy)
    cobs, _ = chunk_env.reset(seed=7)
    via_actor = []
    for c in range(3):
        torch.manual_seed(100 + 8 * c)
        td = actor(TensorDict({k: torch.as_tensor(v) for k, v in cobs.items()}, []))
        via_actor.append(td["action"].numpy())
        cobs = chunk_env.step(td["action"].numpy())[0]
    assert cobs["bank_count"][0] == 3
    np.testing.assert_allclose(np.concatenate(via_actor), np.stack(direct), rtol=0, atol=1e-4)


def test_only_the_chosen_parameters_change():
    policy = tiny_policy()
    actor = ChainActor(policy, trainable=("fine_head",))
    env = ChunkEnv(policy)
    critic = Critic(actor, env.observation_space["critic_state"].shape[0])
    td = actor(obs_batch(env, [0, 1, 2, 3]))
    td["critic_state"] = torch.as_tensor(np.stack([env.reset(seed=s)[0]["critic_state"] for s in range(4)]))
    td["advantage"] = torch.tensor([[1.0], [-1.0], [0.5], [2.0]])
    td["value_target"] = torch.zeros(4, 1)
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    losses = DPPOLoss(actor, critic, clip_epsilon=0.2)(td)
    opt = torch.optim.SGD(actor.trainable_parameters(), lr=0.1)
    (losses["loss_objective"] + losses["loss_critic"]).backward()
    opt.step()
    after = policy.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(k.startswith("net.fine_head.") for k in changed)


def test_ppo_updates_move_the_chain_towards_actions_with_positive_advantage():
    # a bandit on the chunk's actions: the advantage of a chunk is how far right its actions lie; a few
    # rounds of sample-and-update must shift the sampled actions right (a sign or gradient-path bug in the
    # chain's log-probabilities, the clipping or the frozen copy would leave them where they were)
    policy = tiny_policy()
    actor = ChainActor(policy, ft_steps=2, min_std=0.1)
    env = ChunkEnv(policy)
    critic = Critic(actor, env.observation_space["critic_state"].shape[0])
    loss_fn = DPPOLoss(actor, critic, clip_epsilon=0.1)
    opt = torch.optim.Adam(actor.trainable_parameters(), lr=1e-3)
    obs = obs_batch(env, list(range(64)))
    obs["critic_state"] = torch.zeros(64, env.observation_space["critic_state"].shape[0])
    obs["value_target"] = torch.zeros(64, 1)

    def mean_x():  # over the same noise each time (common random numbers), so only the weights differ
        rng = torch.get_rng_state()
        torch.manual_seed(123)
        x = float(actor(obs.clone())["action"][..., 0].mean())
        torch.set_rng_state(rng)
        return x

    torch.manual_seed(1)
    start = mean_x()
    for _ in range(10):
        td = actor(obs.clone())
        td["advantage"] = td["action"][..., 0].mean(1, keepdim=True)
        for _ in range(4):
            opt.zero_grad()
            loss_fn(td)["loss_objective"].backward()
            opt.step()
    assert mean_x() > start + 10.0  # pixels, in a 512-wide table


def test_the_critic_values_a_state_with_no_time_left_at_zero():
    policy = tiny_policy()
    env = ChunkEnv(policy, max_episode_steps=16)
    obs, _ = env.reset(seed=0)
    assert obs["critic_state"][-1] == 1.0
    obs = env.step(np.full((8, 2), 200.0, np.float32))[0]
    assert obs["critic_state"][-1] == 0.5
    obs, _, _, truncated, _ = env.step(np.full((8, 2), 200.0, np.float32))
    assert truncated and obs["critic_state"][-1] == 0.0
    critic = Critic(ChainActor(policy), obs["critic_state"].shape[0])
    states = torch.as_tensor(np.stack([obs["critic_state"], env.reset(seed=1)[0]["critic_state"]]))
    v = critic(states)
    assert v[0, 0] == 0.0 and v[1, 0] != 0.0


def test_a_checkpoint_without_a_refiner_is_refused():
    with pytest.raises(ValueError, match="no refiner"):
        ChainActor(tiny_policy(use_iaar=False))


@pytest.mark.parametrize("collectors", [1, 2])
def test_short_finetune_run_writes_a_loadable_checkpoint(tmp_path, collectors):
    from finetune.train import _atomic_weight_sync
    from hgar_policy.evaluation.evaluate import evaluate

    tiny_policy().save_pretrained(tmp_path / "pre")
    args = FinetuneArgs(algo="dppo", checkpoint=str(tmp_path / "pre"), out=str(tmp_path / "ft"), iterations=2, frames_per_batch=8,
                        num_envs=2, num_collectors=collectors, epochs=1, minibatch=4, critic_warmup=1, eval_every=2,
                        eval_episodes=2, max_episode_steps=24, progress=False, reward="dense")
    if collectors > 1 and not _atomic_weight_sync():  # torchrl 0.14 (LeRobot's venv): refused, by name
        with pytest.raises(ValueError, match="--num-collectors 2 needs torchrl 0.15's atomic weight sync"):
            train(args)
        return
    result = train(args)
    assert result["stopped"] == "done" and result["iterations"] == 2 and result["env_steps"] > 0
    loaded = HGARPolicy.from_pretrained(tmp_path / "ft" / "checkpoint")
    # the recipe's chain (eta 0, floor 0.02 on the last 3 steps) is trained; "mean" saves its step means
    assert (loaded.cfg.sample_eta, loaded.cfg.sample_min_std, loaded.cfg.sample_noise_clip) == (0.0, 0.0, 0.0)
    assert loaded.cfg.extra["finetune"]["chain"] == {"sample_eta": 0.0, "sample_min_std": 0.02, "sample_noise_clip": 3.0,
                                                     "sample_floor_steps": 3}
    assert loaded.cfg.frozen_refiner_steps == 1  # 4 denoising steps, the last 3 fine-tuned
    assert evaluate(loaded, "pusht", 1, videos=0, progress=False, max_episode_steps=8)["metrics"]["episodes"] == 1
    rows = (tmp_path / "ft" / "log.csv").read_text().splitlines()
    assert len(rows) == 4 and rows[-1].split(",")[-2] != ""  # header, the eval before, 2 iterations (evaluated)
    last = dict(zip(rows[0].split(","), rows[-1].split(",")))
    assert float(last["train/value_ev"]) <= 1.0 and float(last["train/value_mse"]) >= 0.0  # the critic's fit
    # --resume continues from the saved iteration
    result = train(FinetuneArgs(**{**vars(args), "iterations": 3, "resume": True}))
    assert result["iterations"] == 3
    with open(tmp_path / "ft" / "log.csv", newline="") as f:  # the resumed run's clock goes on
        elapsed = [float(r["time/elapsed_s"]) for r in csv.DictReader(f)]
    assert len(elapsed) == 4 and elapsed == sorted(elapsed)


def test_same_seed_gives_the_same_fine_tuned_weights(tmp_path):
    from safetensors.torch import load_file

    tiny_policy().save_pretrained(tmp_path / "pre")

    def run(name, seed):
        train(FinetuneArgs(algo="dppo", checkpoint=str(tmp_path / "pre"), out=str(tmp_path / name), iterations=2,
                           frames_per_batch=8, num_envs=2, epochs=1, minibatch=4, critic_warmup=1, eval_every=0,
                           max_episode_steps=24, progress=False, reward="dense", seed=seed))
        weights = load_file(tmp_path / name / "checkpoint" / "model.safetensors")
        import csv

        with open(tmp_path / name / "log.csv", newline="") as f:  # every column but the wall times
            rows = [{k: v for k, v in r.items() if not k.startswith("time/")} for r in csv.DictReader(f)]
        return weights, rows

    (a, log_a), (b, log_b), (c, _) = run("a", 0), run("b", 0), run("c", 1)
    assert log_a == log_b  # env steps, episodes, returns, KL, ... (the wall times aside)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], c[k]) for k in a)


def test_non_finite_reward_stops_with_the_last_good_checkpoint(tmp_path, monkeypatch):
    from hgar_env.pusht import PushTEnv

    tiny_policy().save_pretrained(tmp_path / "pre")
    monkeypatch.setattr(PushTEnv, "_reward", lambda self, cov: math.nan)
    result = train(FinetuneArgs(algo="dppo", checkpoint=str(tmp_path / "pre"), out=str(tmp_path / "ft"), iterations=2,
                                frames_per_batch=4, num_envs=1, eval_every=0, max_episode_steps=16, progress=False))
    assert result["stopped"].startswith("error: the env returned a non-finite reward")
    HGARPolicy.from_pretrained(tmp_path / "ft" / "checkpoint")  # the one written before the first iteration


def test_sb3_residual_env_passes_check_env_and_zero_residual_is_the_policy():
    import gymnasium as gym
    from stable_baselines3.common.env_checker import check_env

    from finetune.residual import ResidualEnv

    check_env(ResidualEnv(tiny_policy(), max_episode_steps=20), warn=False)
    env = ResidualEnv(tiny_policy(), max_episode_steps=20)
    env.reset(seed=5)
    actions = [env.step(np.zeros(2, np.float32))[4]["base_action"] for _ in range(10)]
    alone = tiny_policy()
    raw = gym.make("HGAR-PushT-v0", obs_type="keypoints")
    obs, _ = raw.reset(seed=5)
    alone.reset(1)
    alone.seed_env(0, 5)
    for k, want in enumerate(actions):
        a = alone.select_action(obs, episode_start=k == 0)
        np.testing.assert_array_equal(a, want)
        obs = raw.step(a)[0]


def test_finetune_logs_carry_no_torchrl_info_lines_and_refuse_a_used_directory(tmp_path):
    tiny_policy().save_pretrained(tmp_path / "pre")
    args = FinetuneArgs(algo="dppo", checkpoint=str(tmp_path / "pre"), out=str(tmp_path / "ft"), iterations=1, frames_per_batch=4,
                        num_envs=1, eval_every=0, max_episode_steps=16, progress=False)
    # in a fresh interpreter, as `hgar finetune` runs: there torchrl is first imported inside train()
    import subprocess
    import sys

    code = ("import sys; from finetune.train import FinetuneArgs, train; "
            f"train(FinetuneArgs(algo='dppo', checkpoint={str(tmp_path / 'pre')!r}, out={str(tmp_path / 'ft')!r}, iterations=1, "
            "frames_per_batch=4, num_envs=1, eval_every=0, max_episode_steps=16, progress=False)); "
            "assert 'torchrl' in sys.modules")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "[torchrl][INFO]" not in done.stdout + done.stderr
    with pytest.raises(ValueError, match="already holds a run; pass --resume to continue it or --overwrite"):
        train(args)
    rows = (tmp_path / "ft" / "log.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows] == ["iteration", "1"]


def test_ctrl_c_keeps_the_last_iteration_and_the_command_says_what_to_run_next(tmp_path, monkeypatch, capsys):
    import finetune.train as train_module
    from hgar_app.cli import main as hgar

    tiny_policy().save_pretrained(tmp_path / "pre")
    argv = ["finetune", "--algo", "dppo", "--checkpoint", str(tmp_path / "pre"), "--out", str(tmp_path / "ft"), "--iterations", "3",
            "--frames-per-batch", "4", "--num-envs", "1", "--eval-every", "0", "--max-episode-steps", "16",
            "--no-progress", "--critic-warmup", "0"]
    real, calls = train_module._update, []

    def ctrl_c_in_iteration_2(*a, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*a, **kw)

    monkeypatch.setattr(train_module, "_update", ctrl_c_in_iteration_2)
    assert hgar(argv) == 130
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err == (f"hgar finetune: interrupted; kept the checkpoint after iteration 1 of 3 in {tmp_path / 'ft' / 'checkpoint'}"
                   "; continue with the same command and --resume")
    monkeypatch.setattr(train_module, "_update", real)
    assert hgar(argv + ["--resume"]) == 0
    out = capsys.readouterr().out
    assert "done after 3 iterations" in out and f"next: hgar eval --policy {tmp_path / 'ft' / 'checkpoint'}" in out
    rows = (tmp_path / "ft" / "log.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows] == ["iteration", "1", "2", "3"]


def test_chunk_env_plays_its_own_episode_seeds():
    env = ChunkEnv(tiny_policy(), max_episode_steps=24, seeds=(5, 3))
    played = []
    for step in (True, True, False, True):
        _, info = env.reset()
        played.append(int(info["episode_seed"]))
        if step:
            _, _, _, _, info = env.step(np.full(env.action_space.shape, 256.0, np.float32))
            assert int(info["episode_seed"]) == played[-1]
    assert played == [5, 8, 11, 11]  # a reset before any step replays the episode it skipped
    assert int(env.reset(seed=20)[1]["episode_seed"]) == 20 and int(env.reset()[1]["episode_seed"]) == 20
    first, _ = ChunkEnv(tiny_policy(), max_episode_steps=24, seeds=(5, 3)).reset()
    again, _ = env.reset(seed=5)
    np.testing.assert_array_equal(first["observation"], again["observation"])  # a seed is its episode


def test_resume_continues_the_episode_seeds_where_the_run_stopped(tmp_path, monkeypatch):
    played = []
    reset = ChunkEnv.reset

    def recording(self, **kw):
        out = reset(self, **kw)
        played.append(int(out[1]["episode_seed"]))
        return out

    monkeypatch.setattr(ChunkEnv, "reset", recording)
    tiny_policy().save_pretrained(tmp_path / "pre")
    args = FinetuneArgs(algo="dppo", checkpoint=str(tmp_path / "pre"), out=str(tmp_path / "ft"), iterations=2, frames_per_batch=16,
                        num_envs=2, epochs=1, minibatch=4, critic_warmup=1, eval_every=0, max_episode_steps=16,
                        progress=False, reward="dense")
    train(args)
    first = [s for s in played if s >= 0]
    stopped_at = torch.load(tmp_path / "ft" / "checkpoint" / "finetune_state.pt", weights_only=True)["episode_seeds"].tolist()
    # slot i plays 1,000,000 + i, then + 2 each episode: the two slots never meet
    assert {s % 2 for s in first} == {0, 1} and min(first) == 1_000_000 and len(set(first)) > 2
    played.clear()
    train(FinetuneArgs(**{**vars(args), "iterations": 4, "resume": True}))
    second = [s for s in played if s >= 0]
    finished = set(first) - set(stopped_at)
    assert set(second[:2]) == set(stopped_at)  # each env starts at the episode it stopped in ...
    assert not finished & set(second)  # ... and no finished episode is played again
    assert max(second) > max(first)


def test_each_task_gets_its_recipe_and_a_task_without_one_the_generic_recipe_which_says_so():
    import hgar_env
    from finetune.recipes import ALOHA, GENERIC, GENERIC_QC, PUSHT, PUSHT_M, QC, QC_ALOHA, recipe_for

    # without --algo each task runs its winning method: qc on PushT, the drawer and the mouse, DPPO elsewhere
    assert recipe_for("HGAR-PushT-v0") is QC and recipe_for("HGAR-AlohaMouse-v0") is QC_ALOHA
    assert recipe_for("HGAR-AlohaDrawer-v0") is QC_ALOHA and recipe_for("HGAR-AlohaTowel-v0") is ALOHA
    assert recipe_for("HGAR-PushT-v0", "dppo") is PUSHT and recipe_for("HGAR-AlohaMouse-v0", "dppo") is ALOHA
    assert recipe_for("HGAR-PushT-M-v0") is PUSHT_M and PUSHT_M.settings == PUSHT.settings
    assert recipe_for("HGAR-PushT-M-v0", "qc") is GENERIC_QC and "not measured" in GENERIC_QC.name
    assert QC_ALOHA.settings == {**QC.settings, "samples": 4, "residual_scale": 0.0}  # best-of-4, no residual
    assert all(recipe_for(hgar_env.env_id(task)) is not GENERIC for task in hgar_env.TASKS)  # every task measured
    assert (ALOHA.settings["min_std"], ALOHA.settings["actor_lr"]) == (0.005, 2.5e-6)
    assert {k: v for k, v in ALOHA.settings.items() if k not in ("min_std", "actor_lr")} == \
        {k: v for k, v in PUSHT.settings.items() if k not in ("min_std", "actor_lr")}
    generic = recipe_for("HGAR-NewTask-v0")  # a task added without a measured recipe
    assert generic is GENERIC and "not measured" in generic.name and generic.evidence.startswith("none on this task")
    filled, recipe = FinetuneArgs(algo="dppo", checkpoint="c", out="o").with_recipe("HGAR-PushT-v0")
    assert recipe is PUSHT and all(getattr(filled, k) == v for k, v in PUSHT.settings.items())
    # a flag wins over the recipe; the rest still comes from it
    filled, _ = FinetuneArgs(algo="dppo", checkpoint="c", out="o", eta=0.5, reward="success").with_recipe("HGAR-PushT-v0")
    assert (filled.eta, filled.reward, filled.min_std) == (0.5, "success", PUSHT.settings["min_std"])
    with pytest.raises(ValueError, match="--gamma must be in"):
        FinetuneArgs(algo="dppo", checkpoint="c", out="o", gamma=2.0)


def test_a_run_prints_its_recipe_and_saves_the_settings_it_used(tmp_path, capsys):
    import json

    tiny_policy().save_pretrained(tmp_path / "pre")
    train(FinetuneArgs(algo="dppo", checkpoint=str(tmp_path / "pre"), out=str(tmp_path / "ft"), iterations=1, frames_per_batch=8,
                       num_envs=2, minibatch=4, epochs=1, eval_every=0, max_episode_steps=16, progress=False))
    line = capsys.readouterr().out.splitlines()[0]
    assert line.startswith("hgar finetune: recipe pusht-k3-floor0.02 for HGAR-PushT-v0 (why: docs/results.md#fine-tuning-recipes)")
    assert "reward=progress" in line and "min_std=0.02" in line and "frames_per_batch" not in line  # given by flag
    saved = json.loads((tmp_path / "ft" / "run.json").read_text())["args"]
    assert (saved["reward"], saved["ft_steps"], saved["frames_per_batch"]) == ("progress", 3, 8)
    import csv

    last = list(csv.DictReader(open(tmp_path / "ft" / "log.csv")))[-1]  # where the iteration's time went
    assert float(last["time/collect_s"]) > 0 and float(last["time/update_s"]) > 0 and float(last["time/eval_s"]) >= 0


def test_ratios_beyond_the_clip_are_held_at_it():
    policy = tiny_policy()
    actor = ChainActor(policy, ft_steps=3)
    env = ChunkEnv(policy)
    critic = Critic(actor, env.observation_space["critic_state"].shape[0])
    td = actor(obs_batch(env, [0, 1]))
    td["critic_state"] = torch.zeros(2, env.observation_space["critic_state"].shape[0])
    td["advantage"], td["value_target"] = torch.ones(2, 1), torch.zeros(2, 1)
    with torch.no_grad():
        td["sample_log_prob"] = actor.chain_log_prob(td) - 0.005  # every ratio exp(0.005), about 1.005
    ratio = math.exp(0.005)
    free = DPPOLoss(actor, critic, clip_epsilon=0.01, normalize_advantage=False)(td)
    assert float(free["clip_fraction"]) == 0.0 and float(free["loss_objective"]) == pytest.approx(-ratio, abs=1e-5)
    held = DPPOLoss(actor, critic, clip_epsilon=0.001, normalize_advantage=False)(td)
    assert float(held["clip_fraction"]) == 1.0 and float(held["loss_objective"]) == pytest.approx(-1.001, abs=1e-5)


def test_target_kl_stops_an_iterations_epochs_before_the_chain_moves_too_far(tmp_path, monkeypatch):
    from safetensors.torch import load_file

    calls = []
    forward = DPPOLoss.forward

    def far(self, td):  # every minibatch reports a KL above the target
        out = forward(self, td)
        calls.append(1)
        out["kl_approx"] = torch.tensor(1.0)
        return out

    monkeypatch.setattr(DPPOLoss, "forward", far)
    tiny_policy().save_pretrained(tmp_path / "pre")
    train(FinetuneArgs(algo="dppo", checkpoint=str(tmp_path / "pre"), out=str(tmp_path / "ft"), iterations=2, frames_per_batch=8,
                       num_envs=2, epochs=3, minibatch=4, critic_warmup=0, eval_every=0, max_episode_steps=16,
                       progress=False, target_kl=0.5))
    assert len(calls) == 2  # one minibatch per iteration, of the 6 (3 epochs x 2) it would run
    pre, ft = (load_file(tmp_path / d / "model.safetensors") for d in ("pre", "ft/checkpoint"))
    assert all(torch.equal(pre[k], ft[k]) for k in pre if k.startswith("net.fine_head."))  # no update was taken


def test_without_a_privileged_state_the_critic_reads_the_latents_and_the_time_left():
    policy = tiny_policy()
    actor = ChainActor(policy)
    env = ChunkEnv(policy, max_episode_steps=40)
    assert env.privileged  # PushT's; a task without one has the time left alone as its state
    critic = Critic(actor, 1, latents=True)
    assert critic.in_keys == ["observation", "critic_state"]
    obs = torch.as_tensor(np.stack([env.reset(seed=s)[0]["observation"] for s in range(6)])).view(2, 3, 2, 20)
    time_left = torch.tensor([1.0, 0.5, 0.0]).expand(2, 3)[..., None]
    v = critic(obs, time_left)  # GAE's (envs, time) lead dimensions
    assert v.shape == (2, 3, 1) and torch.all(v[:, 2] == 0)  # no time left: worth 0
    assert not torch.allclose(v[0, 0], v[1, 0])  # the observation reaches it


def test_a_bank_kept_in_fine_tuning_reaches_the_rollouts_and_the_fine_tuned_checkpoint(tmp_path):
    from finetune.train import make_env

    tiny_policy().save_pretrained(tmp_path / "pre")  # a similarity bank of 4
    env = make_env(str(tmp_path / "pre"), None, "dense", [0], 1, 24, bank=("fifo", 2))
    assert env.observation_spec["bank_entries"].shape[-2:] == (2, 32)
    assert env.reset()["bank_entries"].shape[-2:] == (2, 32)
    args = FinetuneArgs(algo="dppo", checkpoint=str(tmp_path / "pre"), out=str(tmp_path / "ft"), iterations=1, frames_per_batch=8,
                        num_envs=2, epochs=1, minibatch=4, critic_warmup=0, eval_every=0, max_episode_steps=24,
                        progress=False, reward="dense", bank_strategy="fifo", bank_size=2)
    assert train(args)["iterations"] == 1
    cfg = HGARPolicy.from_pretrained(tmp_path / "ft" / "checkpoint").cfg
    assert (cfg.bank_strategy, cfg.bank_size) == ("fifo", 2)
    assert HGARPolicy.from_pretrained(tmp_path / "pre").cfg.bank_size == 4  # the pretrained checkpoint is untouched
    with pytest.raises(ValueError, match="--bank-size must be at least 2, got 1"):
        FinetuneArgs(algo="dppo", checkpoint=str(tmp_path / "pre"), bank_size=1)


def test_minutes_stop_before_an_iteration_that_would_end_past_the_budget(tmp_path):
    from finetune.train import out_of_time

    assert out_of_time(50.0, 15.0, 1.0) and not out_of_time(40.0, 15.0, 1.0)  # 50 + 15 s > 60 s, 40 + 15 s is not
    tiny_policy().save_pretrained(tmp_path / "pre")
    result = train(FinetuneArgs(algo="dppo", checkpoint=str(tmp_path / "pre"), out=str(tmp_path / "ft"), iterations=5, minutes=1e-6,
                                frames_per_batch=8, num_envs=2, epochs=1, minibatch=4, critic_warmup=1, eval_every=0,
                                max_episode_steps=24, progress=False, reward="dense"))
    assert (result["stopped"], result["iterations"]) == ("minutes", 1)  # the first iteration always runs
    assert HGARPolicy.from_pretrained(tmp_path / "ft" / "checkpoint").cfg.extra["finetune"]["iterations"] == 1


def test_best_holds_the_policy_of_the_best_in_run_evaluation_and_survives_a_resume(tmp_path, monkeypatch, capsys):
    import json

    from safetensors.torch import load_file

    import finetune.train as train_module
    from hgar_app.cli import main as hgar

    scripted = [0.5, 0.7, 0.7, 0.6, 0.8]  # success at iterations 0 (the pretrained policy), 1, 2, 3, then 4
    monkeypatch.setattr(train_module._Run, "evaluate", lambda self: {"success_rate": scripted.pop(0), "score": 0.5})
    tiny_policy().save_pretrained(tmp_path / "pre")
    argv = ["finetune", "--algo", "dppo", "--checkpoint", str(tmp_path / "pre"), "--out", str(tmp_path / "ft"), "--iterations", "3",
            "--frames-per-batch", "8", "--num-envs", "2", "--minibatch", "4", "--epochs", "1", "--eval-every", "1",
            "--critic-warmup", "0", "--max-episode-steps", "16", "--reward", "dense", "--no-progress"]
    assert hgar(argv) == 0
    best = json.loads((tmp_path / "ft" / "best" / "selection.json").read_text())
    assert (best["iteration"], best["success_rate"], best["key"]) == (1, 0.7, [0.7, 0.5])  # a tie keeps the earlier
    assert f"{tmp_path / 'ft' / 'best'}: the in-run evaluations' best (iteration 1, success 70%" in capsys.readouterr().out
    # best/ is a complete policy: the weights the same run had after iteration 1
    train_module.train(FinetuneArgs(algo="dppo", checkpoint=str(tmp_path / "pre"), out=str(tmp_path / "one"), iterations=1,
                                    frames_per_batch=8, num_envs=2, minibatch=4, epochs=1, eval_every=0,
                                    critic_warmup=0, max_episode_steps=16, reward="dense", progress=False))
    kept, after_one = (load_file(tmp_path / d / "model.safetensors") for d in ("ft/best", "one/checkpoint"))
    last = load_file(tmp_path / "ft" / "checkpoint" / "model.safetensors")
    assert all(torch.equal(kept[k], after_one[k]) for k in kept) and any(not torch.equal(kept[k], last[k]) for k in kept)
    assert HGARPolicy.from_pretrained(tmp_path / "ft" / "best").cfg.extra["finetune"]["iterations"] == 1
    # a resumed run compares with the best the run had: 0.8 at iteration 4 replaces it
    assert hgar(argv[:8] + ["4"] + argv[9:] + ["--resume"]) == 0
    assert json.loads((tmp_path / "ft" / "best" / "selection.json").read_text())["iteration"] == 4 and not scripted


def test_the_selection_key_is_success_then_score_or_the_stages_done():
    from finetune.run import selection_key

    assert selection_key({"success_rate": 0.6, "score": 0.9}) == (0.6, 0.9)
    assert selection_key({"success_rate": 0.6, "stage_rates": {"a": 1.0, "b": 0.5}}) == (0.6, 0.75)
    assert selection_key({"success_rate": 0.6}) == (0.6, 0.0)
    assert selection_key({"success_rate": 0.7, "score": 0.1}) > selection_key({"success_rate": 0.6, "score": 0.9})


def test_chunk_envs_made_without_seeds_do_not_all_play_seed_0():
    policy = tiny_policy()
    first = [ChunkEnv(policy).reset()[0]["observation"] for _ in range(3)]
    assert not np.array_equal(first[0], first[1]) and not np.array_equal(first[1], first[2])
    seeded = [ChunkEnv(policy, seeds=(7, 1)).reset()[0]["observation"] for _ in range(2)]
    np.testing.assert_array_equal(seeded[0], seeded[1])  # its own seeds: reproducible
    np.testing.assert_array_equal(seeded[0], ChunkEnv(policy).reset(seed=7)[0]["observation"])


def _initial_noises(tmp_path, name):
    """The initial noise of every chunk two collector workers draw in one batch."""
    from finetune.train import _collector, _setup

    args = FinetuneArgs(algo="dppo", checkpoint=str(tmp_path / "pre"), out=str(tmp_path / name), frames_per_batch=8, num_envs=1,
                        num_collectors=2, max_episode_steps=24, progress=False)
    args, _ = args.with_recipe("HGAR-PushT-v0")
    run = _setup(args, tmp_path / name, tmp_path / "pre", "cpu")
    collector = _collector(args, run)
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    chains = batch["chain"]
    return chains.reshape(-1, *chains.shape[-3:])[:, 0].flatten(1)  # (chunks, H Da): x_T of each chunk


def test_collector_workers_draw_distinct_noise_and_a_rerun_draws_it_again(tmp_path):
    from finetune.train import _atomic_weight_sync

    if not _atomic_weight_sync():
        pytest.skip("several collectors need torchrl 0.15 (refused by name otherwise: tested above)")
    tiny_policy().save_pretrained(tmp_path / "pre")
    noise = _initial_noises(tmp_path, "a")
    assert len(noise) == 8 and len({tuple(row.tolist()) for row in noise}) == 8  # no chunk shares another's noise
    again = _initial_noises(tmp_path, "b")
    key = lambda rows: sorted(tuple(r.tolist()) for r in rows)  # noqa: E731
    assert key(noise) == key(again)


def test_ddp_ranks_draw_distinct_streams_however_a_run_was_resumed():
    from hgar_policy.train import stream_seed

    seeds = [stream_seed(0, rank, step) for rank in range(1, 9) for step in range(0, 3000, 7)]
    assert len(set(seeds)) == len(seeds)
    assert stream_seed(0, 1, 1000) != stream_seed(0, 2, 0)  # where seed + 1000 * rank + step collided
    assert stream_seed(0, 1, 1000) == stream_seed(0, 1, 1000) and 0 <= stream_seed(3, 1, 5) < 2**63


@pytest.mark.parametrize("name", ["pusht-pixels", "aloha-mouse-pixels"])
def test_dppo_fine_tunes_a_pixel_policy(tmp_path, name):
    """A pixel policy's chunk env has no "observation" key, where torchrl's Gym wrapper would rename a
    "state" key to it: the critic's state is "critic_state", which it keeps."""
    from test_eval_defaults import CHECKPOINTS, _checkpoint

    _checkpoint(tmp_path / "pre", **CHECKPOINTS[name])
    result = train(FinetuneArgs(algo="dppo", checkpoint=str(tmp_path / "pre"), out=str(tmp_path / "ft"), iterations=1,
                                frames_per_batch=4, num_envs=2, epochs=1, minibatch=4, critic_warmup=0, eval_every=1,
                                eval_episodes=1, max_episode_steps=16, progress=False))
    assert result["iterations"] == 1 and result["env_steps"] > 0
    assert HGARPolicy.from_pretrained(tmp_path / "ft" / "checkpoint").cfg.obs_mode == "pixels"
