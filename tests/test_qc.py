"""hgar finetune --algo qc: the chunk critic's targets, the residual and best-of-N, the mixed replay, the run."""

import csv

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from finetune.chunk_env import ChunkEnv
from finetune.qc import CandidateActor, MixedReplay, critic_loss, distill_loss, polyak, residual_loss
from finetune.train import FinetuneArgs, train
from hgar_policy.critic import ChunkCritic, ChunkResidual, feature_dim
from hgar_policy.policy import HGARPolicy
from test_finetune import obs_batch, tiny_policy

F, C = 3, 4  # features and chunk widths of the bandits


def rows(features, chunk, reward, terminated, next_features, next_candidates) -> TensorDict:
    n = len(reward)
    def t(x, dtype=torch.float32):
        return torch.as_tensor(np.asarray(x), dtype=dtype)

    return TensorDict({"features": t(features), "base": t(chunk), "chunk": t(chunk), "reward": t(reward),
                       "terminated": t(terminated, torch.bool), "next_features": t(next_features),
                       "next_candidates": t(next_candidates)}, [n])


def fit(critic, batch, gamma=0.99, updates=600, residual=None):
    torch.manual_seed(0)
    target = ChunkCritic(critic.feature_dim, critic.chunk_dim, critic.members, critic.layers[0].weight.shape[-1])
    target.load_state_dict(critic.state_dict())
    optim = torch.optim.Adam(critic.parameters(), lr=3e-3)
    for _ in range(updates):
        loss, _ = critic_loss(critic, target, residual, batch, gamma)
        optim.zero_grad()
        loss.backward()
        optim.step()
        polyak(target, critic, 0.05)
    return critic


def test_the_ensemble_learns_a_two_chunk_bandits_rewards_and_bootstraps_the_best_next_chunk():
    a, b = np.full(C, 0.5), np.full(C, -0.5)
    s0, s1 = np.zeros(F), np.ones(F)
    # at s1 two terminal chunks pay 1 and 0; from s0 one chunk leads to s1, paying nothing itself
    batch = rows([s1, s1, s0], [a, b, a], [1.0, 0.0, 0.0], [True, True, False], [s1, s1, s1],
                 [[a, b], [a, b], [a, b]])
    critic = fit(ChunkCritic(F, C, members=4, width=32), batch)
    with torch.no_grad():
        q = critic(torch.as_tensor(np.stack([s1, s1, s0]), dtype=torch.float32),
                   torch.as_tensor(np.stack([a, b, a]), dtype=torch.float32))
    np.testing.assert_allclose(q.mean(0).numpy(), [1.0, 0.0, 0.99], atol=0.05)  # r, r, gamma max_j Q(s1, c_j)
    assert float(q.std(0).max()) < 0.05  # every member, not only their mean
    pick = critic.select(torch.as_tensor(s1[None], dtype=torch.float32),
                         torch.as_tensor(np.stack([b, a])[None], dtype=torch.float32))
    assert pick.tolist() == [1]  # the candidate worth more


def test_the_residual_moves_each_chunk_towards_the_critics_higher_value_within_its_scale():
    torch.manual_seed(0)
    critic = ChunkCritic(F, C, members=2, width=16)
    with torch.no_grad():  # a critic whose value rises with the chunk's first element only
        for layer in critic.layers:
            layer.weight.zero_()
            layer.bias.zero_()
        critic.layers[0].weight[:, F, 0] = 1.0
        critic.layers[1].weight[:, 0, 0] = 1.0
        critic.layers[2].weight[:, 0, 0] = 1.0
        critic.norms[0].fill_(1.0)
        critic.shifts[0].fill_(0.0)
    residual = ChunkResidual(F, C, scale=0.1, width=16)
    feats, base = torch.zeros(64, F), torch.rand(64, C) - 0.5
    assert torch.equal(residual(feats, base), base)  # zero at the start: the base policy exactly
    optim = torch.optim.Adam(residual.parameters(), lr=1e-2)
    for _ in range(200):
        loss = residual_loss(critic, residual, TensorDict({"features": feats, "base": base}, [64]))
        optim.zero_grad()
        loss.backward()
        optim.step()
    moved = (residual(feats, base) - base).detach()
    # every chunk's first element moved most of the way to the scale (the tanh bound slows the last of it:
    # over seeds 0-5 the least-moved chunk ends at 0.062-0.092), and nothing past the scale
    assert float(moved[:, 0].min()) > 0.05 and float(moved[:, 0].mean()) > 0.08
    assert float(moved.abs().max()) <= 0.1 + 1e-6


def test_each_batch_draws_its_demonstration_share():
    def marked(n, value):
        return rows(np.zeros((n, F)), np.zeros((n, C)), np.full(n, value), np.zeros(n, bool), np.zeros((n, F)),
                    np.zeros((n, 2, C)))

    replay = MixedReplay(marked(100, 1.0), capacity=1000, batch=64, demo_share=0.25)
    assert float(replay.sample()["reward"].mean()) == 1.0  # no online chunk yet: all from the demonstrations
    replay.extend(marked(500, 0.0))
    for _ in range(5):
        assert int(replay.sample()["reward"].sum()) == 16  # 25 % of 64, every batch
    with pytest.raises(ValueError, match=r"demo_share must lie in \[0, 1\]"):
        MixedReplay(marked(4, 1.0), 10, 4, 1.5)


def test_best_of_n_runs_the_sampled_chunk_the_critic_values_most():
    base = tiny_policy()
    cfg = base.cfg.replace(select_samples=8, critic_members=2, critic_width=16)
    policy = HGARPolicy(cfg, base.normalizer)
    policy.load_state_dict({**base.state_dict(), **{k: v for k, v in policy.state_dict().items() if k.startswith("critic.")}})
    chunk_dim = cfg.n_action_steps * cfg.action_dim
    # a bandit at every state: the value of a chunk is its mean x action; the critic learns it from samples
    chunks = torch.rand(512, chunk_dim) * 2 - 1
    feats = torch.rand(512, policy.critic.feature_dim) * 2 - 1
    reward = chunks.view(512, -1, 2)[:, :, 0].mean(1)
    batch = rows(feats, chunks, reward, np.ones(512, bool), feats, chunks[:, None])
    fit(policy.critic, batch, updates=400)
    obs = np.full(20, 256.0, np.float32)

    def mean_x(p, seed):
        p.seed([seed])
        return float(np.mean(p.predict_action_chunk(obs)[: cfg.n_action_steps, 0]))

    picked = [mean_x(policy.eval(), s) for s in range(20)]
    plain = [mean_x(base, s) for s in range(20)]
    # the same first sample of each seed is among the 8 the critic chose from: never a worse pick than it
    assert np.mean(picked) > np.mean(plain) + 5.0 and sum(p >= q - 1e-3 for p, q in zip(picked, plain)) >= 18


def test_a_pessimistic_pick_prefers_the_chunk_its_critics_agree_on(monkeypatch):
    critic = ChunkCritic(4, 6, members=2, width=8)
    # two candidates at one state: the first valued 1.0 by both members, the second 0.0 and 3.0 (mean 1.5,
    # standard deviation 2.12)
    q = torch.tensor([[[1.0, 0.0]], [[1.0, 3.0]]])
    monkeypatch.setattr(critic, "forward", lambda feats, chunk, members=None: q)
    feats, cands = torch.zeros(1, 4), torch.zeros(1, 2, 6)
    assert critic.select(feats, cands).tolist() == [1]  # the highest mean
    assert critic.select(feats, cands, pessimism=0.2).tolist() == [1]  # 1.5 - 0.42 > 1.0
    assert critic.select(feats, cands, pessimism=0.3).tolist() == [0]  # 1.5 - 0.64 < 1.0
    with pytest.raises(ValueError, match="select_pessimism"):
        tiny_policy().cfg.replace(select_pessimism=1.0)  # one sample: nothing to pick among


def test_candidate_offsets_start_at_the_sample_and_ramp_to_a_direction_over_the_executed_steps():
    from hgar_policy.model import candidate_offsets

    g = torch.Generator().manual_seed(0)
    off = candidate_offsets(400, 4, 16, 8, 2, 0.1, g).view(400, 4, 16, 2)
    assert torch.equal(off[:, 0], torch.zeros(400, 16, 2))  # each row's first candidate is the refiner's own
    end = off[:, 1:, 7]
    torch.testing.assert_close(off[:, 1:, :8], end[:, :, None] * (torch.arange(8) + 1)[None, None, :, None] / 8)
    assert torch.equal(off[:, 1:, 8:], end[:, :, None].expand(-1, -1, 8, -1))  # held after the executed steps
    assert 0.09 < float(end.std()) < 0.11 and abs(float(end.mean())) < 0.01
    same = candidate_offsets(400, 4, 16, 8, 2, 0.1, torch.Generator().manual_seed(0))
    assert torch.equal(same.view_as(off), off)  # its generator's stream, nothing else


def test_spread_candidates_differ_by_their_direction_and_keep_the_refiners_first_sample():
    policy = tiny_policy()
    cfg = policy.cfg
    critic = ChunkCritic(feature_dim(cfg), cfg.n_action_steps * cfg.action_dim, members=2, width=16)
    env = ChunkEnv(policy, reward="progress")
    obs = obs_batch(env, range(8))
    env.close()
    from hgar_policy.model import candidate_offsets

    def sample(spread):
        torch.manual_seed(5)
        out = CandidateActor(policy, critic, None, samples=4, spread=spread).sample(obs)["horizons"]
        return out.unflatten(-1, (cfg.horizon, cfg.action_dim))

    plain = sample(0.0)  # the chains alone; the offsets are the next draws of the same stream
    offsets = candidate_offsets(8, 4, cfg.horizon, cfg.n_action_steps, cfg.action_dim, 0.3).view_as(plain)
    spread = sample(0.3)
    torch.testing.assert_close(spread, (plain + offsets).clamp(-1, 1))
    torch.testing.assert_close(spread[:, 0], plain[:, 0])  # the refiner's own sample is always a candidate
    assert float((spread - plain)[:, 1:].abs().mean()) > 0.05
    with pytest.raises(ValueError, match="give --samples 2 or more"):
        CandidateActor(policy, critic, ChunkResidual(feature_dim(cfg), critic.chunk_dim, 0.1), samples=1, spread=0.1)
    with pytest.raises(ValueError, match="select_spread"):
        cfg.replace(select_spread=0.1)  # one sample: nothing to move apart


def test_distilling_the_critics_pick_moves_the_refiners_own_samples_toward_the_higher_value():
    """PA-RL's update on a bandit: a chunk is worth its mean x action; after distillation the refiner's
    own samples (not the critic's pick among them) carry most of best-of-8's gain."""
    policy = tiny_policy()
    cfg = policy.cfg
    C = cfg.n_action_steps * cfg.action_dim
    critic = ChunkCritic(feature_dim(cfg), C, members=2, width=32)
    torch.manual_seed(0)
    chunks, feats = torch.rand(512, C) * 2 - 1, torch.rand(512, feature_dim(cfg)) * 2 - 1
    fit(critic, rows(feats, chunks, chunks.view(512, -1, 2)[:, :, 0].mean(1), np.ones(512, bool), feats,
                     chunks[:, None]), updates=400)
    actor = CandidateActor(policy, critic, None, samples=8, distill=True)
    env = ChunkEnv(policy, reward="progress")
    obs = obs_batch(env, range(16))
    env.close()

    def value(chunk):  # (..., C) -> the bandit's value of each
        return chunk.unflatten(-1, (-1, 2))[..., 0].mean(-1)

    torch.manual_seed(1)
    sampled = actor.sample(obs)
    before = float(value(sampled["candidates"]).mean())
    best = float(value(sampled["candidates"]).max(1).values.mean())
    batch = TensorDict({k: sampled[k] for k in ("features", "horizons", "refiner_cond")}, [16])
    head = policy.net.fine_head.requires_grad_(True)
    optim = torch.optim.Adam(head.parameters(), lr=1e-3)
    for _ in range(300):
        loss, _ = distill_loss(policy, critic, None, batch)
        optim.zero_grad()
        loss.backward()
        optim.step()
    torch.manual_seed(2)
    after = float(value(actor.sample(obs)["candidates"]).mean())
    assert best > before + 0.2  # the picks are worth more than a sample
    assert after > before + 0.5 * (best - before)
    assert all(not p.requires_grad or n.startswith("net.fine_head.") for n, p in policy.named_parameters())


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    from hgar_env.data.collect import collect

    out = tmp_path_factory.mktemp("qc") / "demos.zarr"
    collect("pusht", 2, out, progress=False)
    return out


def qc_args(tmp_path, dataset, **kw):
    return FinetuneArgs(**{**dict(checkpoint=str(tmp_path / "pre"), out=str(tmp_path / "ft"), algo="qc", iterations=2,
                                  frames_per_batch=8, num_envs=2, critic_warmup=1, eval_every=2, eval_episodes=2,
                                  max_episode_steps=24, progress=False, demos=str(dataset), utd=1.0, batch_size=16,
                                  critic_members=2, critic_width=16, samples=2), **kw})


def test_a_qc_run_writes_a_policy_that_corrects_and_picks_and_resumes_with_its_replay(tmp_path, demos):
    from hgar_policy.evaluation.evaluate import evaluate

    tiny_policy().save_pretrained(tmp_path / "pre")
    args = qc_args(tmp_path, demos)
    result = train(args)
    assert result["stopped"] == "done" and result["iterations"] == 2
    loaded = HGARPolicy.from_pretrained(tmp_path / "ft" / "checkpoint")
    cfg = loaded.cfg
    assert (cfg.select_samples, cfg.critic_members, cfg.residual_scale) == (2, 2, 0.1)
    assert cfg.extra["finetune"]["algo"] == "qc" and cfg.extra["finetune"]["critic_updates"] == 16  # utd 1 x 16 chunks
    pretrained = HGARPolicy.from_pretrained(tmp_path / "pre")
    same = {k: v for k, v in pretrained.state_dict().items()}
    assert all(torch.equal(loaded.state_dict()[k], v) for k, v in same.items())  # the refiner untouched
    assert evaluate(loaded, "pusht", 1, videos=0, progress=False, max_episode_steps=8)["metrics"]["episodes"] == 1
    with open(tmp_path / "ft" / "log.csv", newline="") as f:
        log = list(csv.DictReader(f))
    assert [r["train/greedy"] for r in log[1:]] == ["1", "1"] and float(log[-1]["train/demo_rows"]) == 8  # half of 16
    assert all(float(r[k]) >= 0 for r in log[1:] for k in ("time/collect_s", "time/update_s"))
    replay = tmp_path / "ft" / "replay"
    demo_rows = torch.load(replay / "demos.pt", weights_only=False)
    assert len(demo_rows) > 10 and bool(demo_rows["terminated"].any())  # both demonstrations, ending in success
    online = [torch.load(replay / f"iter_{i:04d}.pt", weights_only=False) for i in (1, 2)]
    assert [len(o) for o in online] == [8, 8]
    # resumed: the replay it stopped with (demonstrations and both iterations' chunks) and its critic
    from finetune.qc_run import setup
    from finetune.train import _with_recipe

    resumed = FinetuneArgs(**{**vars(args), "iterations": 3, "resume": True})
    result = train(resumed)
    assert result["iterations"] == 3
    run = setup(_with_recipe(resumed, tmp_path / "pre"), tmp_path / "ft", tmp_path / "ft" / "checkpoint", "cpu")
    run.load(torch.load(tmp_path / "ft" / "checkpoint" / "finetune_state.pt", weights_only=True))
    run.prepare()
    assert len(run.replay.online) == 24 and len(run.replay.demos) == len(demo_rows) and run.updates == 24
    (replay / "iter_0002.pt").write_bytes(b"not a replay")  # a damaged shard is named, not half-read
    with pytest.raises(ValueError, match="iter_0002.pt: unreadable replay file"):
        train(FinetuneArgs(**{**vars(args), "iterations": 4, "resume": True}))


def test_a_qc_run_distilling_into_the_refiner_saves_and_resumes_its_fine_head(tmp_path, demos):
    from finetune.qc_run import setup
    from finetune.train import _with_recipe

    tiny_policy().save_pretrained(tmp_path / "pre")
    args = qc_args(tmp_path, demos, refiner_lr=1e-3, residual_scale=0.0, samples=4)
    assert train(args)["iterations"] == 2
    pretrained = HGARPolicy.from_pretrained(tmp_path / "pre").state_dict()
    tuned = HGARPolicy.from_pretrained(tmp_path / "ft" / "checkpoint")
    changed = {k for k, v in pretrained.items() if not torch.equal(tuned.state_dict()[k], v)}
    assert changed and all(k.startswith("net.fine_head.") for k in changed)  # the fine head learned, nothing else
    assert tuned.cfg.extra["finetune"]["refiner_lr"] == 1e-3 and tuned.cfg.select_samples == 4
    with open(tmp_path / "ft" / "log.csv", newline="") as f:
        log = list(csv.DictReader(f))
    assert log[1]["train/distill_loss"] == "" and float(log[2]["train/distill_loss"]) > 0  # after the warm-up only
    demo_rows = torch.load(tmp_path / "ft" / "replay" / "demos.pt", weights_only=False)
    assert demo_rows["horizons"].shape[1:] == (4, 16 * 2) and demo_rows["refiner_cond"].shape[1:] == (16, 32)
    resumed = FinetuneArgs(**{**vars(args), "iterations": 3, "resume": True})
    run = setup(_with_recipe(resumed, tmp_path / "pre"), tmp_path / "ft", tmp_path / "ft" / "checkpoint", "cpu")
    run.load(torch.load(tmp_path / "ft" / "checkpoint" / "finetune_state.pt", weights_only=True))
    saved = {k.removeprefix("net.fine_head."): v for k, v in tuned.state_dict().items() if k.startswith("net.fine_head.")}
    assert all(torch.equal(run.policy.net.fine_head.state_dict()[k], v) for k, v in saved.items())
    assert train(resumed)["iterations"] == 3
    with pytest.raises(ValueError, match="give --samples 2 or more"):
        train(qc_args(tmp_path, demos, refiner_lr=1e-3, samples=1, out=str(tmp_path / "e")))


def test_a_qc_run_with_spread_candidates_saves_a_policy_that_spreads_them(tmp_path, demos):
    tiny_policy().save_pretrained(tmp_path / "pre")
    assert train(qc_args(tmp_path, demos, candidate_spread=0.05, residual_scale=0.0, samples=3))["iterations"] == 2
    tuned = HGARPolicy.from_pretrained(tmp_path / "ft" / "checkpoint")
    assert tuned.cfg.select_spread == 0.05 and tuned.cfg.select_samples == 3
    assert tuned.cfg.extra["finetune"]["candidate_spread"] == 0.05
    with pytest.raises(ValueError, match=r"--candidate-spread must be in \[0, 1\]"):
        qc_args(tmp_path, demos, candidate_spread=1.5)


def test_a_best_of_n_checkpoint_evaluates_at_hgar_eval_s_defaults(tmp_path):
    """With the prediction picture (the defaults), the predicted frames are one per row, drawn from the
    row's generator, not one per candidate chunk."""
    from hgar_app.cli import main as hgar

    base = tiny_policy()
    policy = HGARPolicy(base.cfg.replace(select_samples=4, critic_members=2, critic_width=16), base.normalizer)
    policy.save_pretrained(tmp_path / "bo4")
    assert hgar(["eval", "--policy", str(tmp_path / "bo4"), "--episodes", "1", "--max-steps", "24",
                 "--out", str(tmp_path / "eval"), "--no-progress"]) == 0
    assert (tmp_path / "eval" / "prediction.png").exists()


def test_dart_demonstrations_replay_into_the_replay_with_their_noise_drawn_again(tmp_path, demos):
    import gymnasium as gym

    from finetune.qc import demo_transitions
    from hgar_env.data import dataset
    from hgar_env.data.collect import collect, executed_actions
    from hgar_env.data.merge import merge

    # the recorded actions of a DART episode are the expert's; its env executed them plus its noise
    collect("pusht", 1, tmp_path / "dart.zarr", seed_start=9, progress=False, action_noise=0.01)
    merge([str(demos), str(tmp_path / "dart.zarr")], tmp_path / "pool.zarr")
    policy = tiny_policy()
    critic = ChunkCritic(feature_dim(policy.cfg), policy.cfg.n_action_steps * policy.cfg.action_dim, members=2, width=16)
    rows, info = demo_transitions(tmp_path / "pool.zarr", policy, CandidateActor(policy, critic, None, samples=2),
                                  None, "progress")
    pooled = dataset.load(tmp_path / "pool.zarr")
    recorded = pooled.episode(2)["action"].astype(np.float32)
    executed = executed_actions(recorded, gym.make("HGAR-PushT-v0").action_space, {"scale": 0.01, "steps": 10.0}, 9)
    assert 0.5 < float(np.abs(executed - recorded).mean()) < 20  # 0.01 of a 512-pixel range, time-correlated
    Ta = policy.cfg.n_action_steps
    chunks = -(-len(executed) // Ta)
    assert info == {"episodes": 3, "chunks": len(rows)} and rows["terminated"][-1]  # it ends as recorded: pushed home
    padded = np.concatenate([executed, np.repeat(executed[-1:], chunks * Ta - len(executed), 0)])
    expected = policy.normalizer.normalize("action", torch.as_tensor(padded)).reshape(chunks, -1)
    torch.testing.assert_close(rows["chunk"][-chunks:], expected.float())  # what was executed, not what was recorded
    assert executed_actions(recorded, gym.make("HGAR-PushT-v0").action_space, None, 9) is recorded  # a clean one as is


def test_qc_refuses_what_it_cannot_run(tmp_path, demos):
    tiny_policy().save_pretrained(tmp_path / "pre")
    with pytest.raises(ValueError, match="--num-collectors 1"):
        train(qc_args(tmp_path, demos, num_collectors=2))
    with pytest.raises(ValueError, match="give --samples 2 or more"):
        train(qc_args(tmp_path, demos, residual_scale=0.0, samples=1, out=str(tmp_path / "b")))
    with pytest.raises(FileNotFoundError, match="no demonstrations at"):
        train(qc_args(tmp_path, demos, demos=str(tmp_path / "none.zarr"), out=str(tmp_path / "c")))
    other = tmp_path / "aloha.zarr"
    from hgar_env.data.collect import collect

    collect("aloha-mouse", 1, other, progress=False)
    with pytest.raises(ValueError, match="holds HGAR-AlohaMouse-v0 demonstrations"):
        train(qc_args(tmp_path, demos, demos=str(other), out=str(tmp_path / "d")))


@pytest.mark.parametrize("name", ["pusht-pixels", "aloha-mouse-pixels", "aloha-mouse-pixels-keypoints"])
def test_qc_runs_a_pixel_policy_at_its_own_image_size(tmp_path, name):
    from hgar_env.data.collect import collect
    from test_eval_defaults import CHECKPOINTS, _checkpoint

    task = "aloha-mouse" if name.startswith("aloha") else "pusht"
    collect(task, 1, tmp_path / "demos.zarr", progress=False)
    _checkpoint(tmp_path / "pre", **CHECKPOINTS[name])  # 32 px cameras: the chunk envs are made at that size
    result = train(FinetuneArgs(checkpoint=str(tmp_path / "pre"), out=str(tmp_path / "ft"), algo="qc", iterations=1,
                                frames_per_batch=4, num_envs=2, critic_warmup=0, eval_every=1, eval_episodes=1,
                                max_episode_steps=16, progress=False, demos=str(tmp_path / "demos.zarr")))
    cfg = HGARPolicy.from_pretrained(tmp_path / "ft" / "checkpoint").cfg
    assert result["iterations"] == 1
    # each task's qc recipe: PushT's a residual over one sample, ALOHA's best-of-4 with none
    assert (cfg.residual_scale, cfg.select_samples) == ((0.0, 4) if task.startswith("aloha") else (0.1, 1))


def test_hgar_eval_samples_sets_how_many_chunks_a_best_of_n_checkpoint_picks_among(tmp_path):
    import json

    from hgar_app.cli import main as hgar

    base = tiny_policy()
    policy = HGARPolicy(base.cfg.replace(select_samples=4, critic_members=2, critic_width=16), base.normalizer)
    policy.load_state_dict({**base.state_dict(), **{k: v for k, v in policy.state_dict().items() if k.startswith("critic.")}})
    policy.save_pretrained(tmp_path / "bo4")
    base.save_pretrained(tmp_path / "base")
    common = ["--episodes", "2", "--max-steps", "24", "--videos", "0", "--no-progress"]
    outcome = {}
    for name, extra in (("one", ["--policy", str(tmp_path / "bo4"), "--samples", "1"]), ("base", ["--policy", str(tmp_path / "base")]),
                        ("eight", ["--policy", str(tmp_path / "bo4"), "--samples", "8"])):
        assert hgar(["eval", *extra, *common, "--out", str(tmp_path / name)]) == 0
        outcome[name] = json.loads((tmp_path / name / "results.json").read_text())
    assert [outcome[n]["policy"]["select_samples"] for n in ("one", "base", "eight")] == [1, 1, 8]
    # one sample, no pick: the refiner's own chunks, so the plain policy's episodes exactly
    played = {n: [(e["ret"], e["score"]) for e in outcome[n]["episodes"]] for n in outcome}
    assert played["one"] == played["base"] and played["eight"] != played["base"]  # the critic's picks move the agent
    with pytest.raises(ValueError, match="no chunk critic to pick among samples"):
        base.keep_samples(4)
    assert hgar(["eval", "--policy", str(tmp_path / "bo4"), "--samples", "0", *common]) == 2
    # a lower bound instead of the mean: recorded, named in the default run name, bounded
    lcb = tmp_path / "lcb"
    assert hgar(["eval", "--policy", str(tmp_path / "bo4"), "--pessimism", "1", *common, "--out", str(lcb)]) == 0
    assert json.loads((lcb / "results.json").read_text())["policy"]["select_pessimism"] == 1.0
    assert outcome["eight"]["policy"]["select_pessimism"] == 0.0
    assert hgar(["eval", "--policy", str(tmp_path / "bo4"), "--pessimism", "-1", *common]) == 2
    assert hgar(["eval", "--policy", str(tmp_path / "bo4"), "--samples", "1", "--pessimism", "1", *common]) == 2  # not ignored
    assert hgar(["eval", "--policy", "random", "--task", "pusht", "--pessimism", "1", *common, "--out", str(tmp_path / "r")]) == 2


def test_qc_settings_given_to_a_dppo_run_are_refused_not_ignored(tmp_path, demos):
    tiny_policy().save_pretrained(tmp_path / "pre")
    with pytest.raises(ValueError, match=r"--samples, --utd, --demos, --critic-members, --critic-width, --batch-size "
                                         r"are settings of --algo qc, and this run is dppo's"):
        train(qc_args(tmp_path, demos, algo="dppo"))
    assert not (tmp_path / "ft").exists()
