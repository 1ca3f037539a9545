"""H-GAR: shapes, losses and gradients, the memory bank, the samplers, checkpoints and resume."""

import json

import numpy as np
import pytest
import torch

from hgar_env.data.dataset import Demos
from hgar_policy.config import HGARConfig, preset
from hgar_policy.data import TrainingData, fit_normalizer
from hgar_policy.diffusion import NoiseSchedule, log_prob
from hgar_policy.memory import MemoryBank
from hgar_policy.model import HGARModel
from hgar_policy.policy import HGARPolicy


def fake_demos(lengths=(40, 30, 50), seed=0):
    """PushT-shaped steps: state, keypoints, actions, with a smooth trajectory per episode."""
    rng = np.random.default_rng(seed)
    n = sum(lengths)
    t = np.arange(n, dtype=np.float64)
    state = np.stack([100 + t % 40, 200 + rng.normal(0, 1, n), 250 + t % 7, 260 + t % 5, (t / 50) % 6], axis=1)
    data = {
        "state": state,
        "keypoint": rng.uniform(50, 450, (n, 9, 2)),
        "action": (state[:, :2] + rng.normal(0, 3, (n, 2))).astype(np.float32),
        "reward": np.zeros(n),
    }
    return Demos(data=data, episode_ends=np.cumsum(lengths), meta={"episode_instruction": np.zeros(len(lengths), np.int64)},
                 attrs={"instructions": ["push"], "env_id": "HGAR-PushT-v0"})


def tiny_cfg(**kw):
    base = dict(obs_mode="lowdim", width=32, depth=1, heads=2, head_width=32, head_depth=1, bank_size=4,
                bank_history=6, instructions=("push",))
    return preset("tiny", **{**base, **kw})


def batch_for(cfg, demos=None, n=8, seed=0):
    demos = demos or fake_demos()
    norm = fit_normalizer(demos, cfg)
    data = TrainingData(demos, cfg, norm, np.arange(demos.n_episodes))
    return norm, data, data.batch(np.random.default_rng(seed).integers(0, len(data), n))


@pytest.mark.parametrize("name", ["tiny", "small", "paper"])
def test_presets_and_derived_sizes(name):
    cfg = preset(name)
    assert cfg.future_offsets[-1] == cfg.horizon
    assert cfg.tokens_per_frame == (cfg.latent_size // cfg.patch_size) ** 2
    assert HGARConfig.from_json(cfg.to_json()) == cfg
    if name == "paper":
        assert (cfg.n_obs_steps * cfg.obs_stride, cfg.n_action_steps, cfg.horizon) == (16, 8, 32)


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="bank_strategy"):
        HGARConfig(bank_strategy="lru")
    with pytest.raises(ValueError, match="n_action_steps"):
        HGARConfig(n_action_steps=40)
    with pytest.raises(ValueError, match="unknown preset 'huge'; valid: tiny, small, paper"):
        preset("huge")
    with pytest.raises(ValueError, match="unknown H-GAR config keys"):
        HGARConfig.from_json(json.dumps({"type": "hgar", "version": 1, "colour": 3}))


@pytest.mark.parametrize("obs_mode", ["lowdim", "pixels"])
def test_forward_shapes_losses_and_gradients_reach_every_module(obs_mode):
    torch.manual_seed(0)
    cfg = tiny_cfg(obs_mode=obs_mode, patch_size=3)
    B, To, F, N, Dt = 4, cfg.n_obs_steps, cfg.n_future_frames, cfg.tokens_per_frame, cfg.token_dim
    batch = {
        "obs_tokens": torch.randn(B, To, N, Dt), "future_tokens": torch.randn(B, F, N, Dt),
        "agent_pos": torch.randn(B, To, 2), "action": torch.rand(B, cfg.horizon, 2) * 2 - 1,
        "action_is_pad": torch.zeros(B, cfg.horizon, dtype=torch.bool), "text": torch.randn(B, 8),
        "past_action": torch.randn(B, cfg.bank_history * cfg.n_action_steps, 2),
        "past_action_is_pad": torch.zeros(B, cfg.bank_history * cfg.n_action_steps, dtype=torch.bool),
    }
    model = HGARModel(cfg, text_dim=8)
    # the zero-initialised head outputs and AdaLN gates pass no gradient upstream at first: two steps open them
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    for _ in range(2):
        model(batch)[0].backward()
        opt.step()
        opt.zero_grad()
    loss, info = model(batch)
    assert set(info) == {"loss_goal", "loss_coarse", "loss_inter", "loss_fine"}
    assert torch.isfinite(loss) and all(torch.isfinite(v) for v in info.values())
    loss.backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, f"no gradient reaches {name}"
    out = model.predict(batch["obs_tokens"][:2], batch["text"][:2], batch["agent_pos"][:2], with_frames=True)
    assert out["action"].shape == (2, cfg.horizon, 2) and out["action"].abs().max() <= 1.0
    assert out["frames"].shape == (2, F, N, Dt)


def test_the_chunk_heads_temporal_mixing_is_its_conv1d_on_the_same_weights():
    from hgar_policy.model import ChunkDenoiser, _temporal_conv

    torch.manual_seed(0)
    head = ChunkDenoiser(action_dim=2, cond_dim=24, width=32, depth=2)
    h = torch.randn(3, 16, 32, requires_grad=True)
    for conv in head.mix:
        want = conv(h.transpose(1, 2)).transpose(1, 2)
        got = _temporal_conv(h, conv)
        torch.testing.assert_close(got, want, rtol=0, atol=1e-5)
        g_want = torch.autograd.grad(want.square().sum(), (h, conv.weight))
        g_got = torch.autograd.grad(got.square().sum(), (h, conv.weight))
        for a, b in zip(g_got, g_want):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("cross", [False, True])
def test_attention_is_torchs_multihead_attention_on_the_same_parameters(cross):
    from hgar_policy.model import Attention

    torch.manual_seed(0)
    attn = Attention(64, 4, cross=cross).eval()
    x, kv = torch.randn(3, 5, 64), torch.randn(3, 7, 64)
    pad = torch.zeros(3, 7, dtype=torch.bool)
    pad[0, 3:], pad[2, 1:] = True, True
    q = attn.norm_q(x)
    k = attn.norm_kv(kv) if cross else q
    want, _ = attn.attn(q, k, k, key_padding_mask=pad if cross else None, need_weights=False)
    # the float32 core that autocast runs, against torch's module
    torch.testing.assert_close(attn._attend(q, k, pad if cross else None), want, rtol=0, atol=1e-6)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = attn(x, kv, pad) if cross else attn(x)
    torch.testing.assert_close(got.float(), x + want, rtol=0, atol=0.05)


def test_a_bf16_autocast_step_matches_float32():
    # pretraining runs under bf16 autocast on CPUs with bf16 units: same losses and gradients, to bf16's precision
    torch.manual_seed(0)
    cfg = tiny_cfg(width=64, heads=4, head_width=64)
    _, _, batch = batch_for(cfg, n=16)
    model = HGARModel(cfg, text_dim=8)
    batch = {**{k: v for k, v in batch.items() if k != "instruction"}, "text": torch.randn(16, 8)}
    results = []
    for enabled in (False, True):
        torch.manual_seed(1)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=enabled):
            loss, info = model(batch)
        model.zero_grad()
        loss.backward()
        grad = torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None])
        results.append((loss.detach(), grad))
    (l32, g32), (l16, g16) = results
    assert l16.dtype == torch.float32 and abs(float(l16 - l32)) < 0.02 * float(l32)
    assert float(torch.nn.functional.cosine_similarity(g32, g16, dim=0)) > 0.99


@pytest.mark.parametrize("kw, losses", [
    (dict(use_gos=False), {"loss_goal", "loss_coarse", "loss_fine"}),
    (dict(use_iaar=False), {"loss_goal", "loss_coarse", "loss_inter"}),
    (dict(use_bank=False), {"loss_goal", "loss_coarse", "loss_inter", "loss_fine"}),
    (dict(goal_strategy="uniform"), {"loss_goal", "loss_coarse", "loss_inter", "loss_fine"}),
    (dict(goal_strategy="random"), {"loss_goal", "loss_coarse", "loss_inter", "loss_fine"}),
])
def test_ablation_switches(kw, losses):
    cfg = tiny_cfg(**kw)
    _, _, batch = batch_for(cfg)
    policy = HGARPolicy(cfg, fit_normalizer(fake_demos(), cfg))
    loss, info = policy(batch)
    assert set(info) == losses and torch.isfinite(loss)
    assert (policy.net.chunk_encoder is None) == (not cfg.use_bank or not cfg.use_iaar)


def test_bank_dropout_empties_the_bank_of_that_share_of_training_windows_only():
    torch.manual_seed(0)
    cfg = tiny_cfg(bank_dropout=0.5)
    B, L = 400, cfg.bank_history * cfg.n_action_steps
    batch = {
        "obs_tokens": torch.randn(B, cfg.n_obs_steps, 1, cfg.token_dim), "future_tokens": torch.randn(B, cfg.n_future_frames, 1, cfg.token_dim),
        "agent_pos": torch.randn(B, cfg.n_obs_steps, 2), "action": torch.rand(B, cfg.horizon, 2) * 2 - 1,
        "action_is_pad": torch.zeros(B, cfg.horizon, dtype=torch.bool), "text": torch.randn(B, 8),
        "past_action": torch.randn(B, L, 2), "past_action_is_pad": torch.zeros(B, L, dtype=torch.bool),
    }
    batch["past_action_is_pad"][:100, : L // 2] = True  # windows near their episode's start
    model = HGARModel(cfg, text_dim=8)
    banks = []
    real = model.bank_from_history
    model.bank_from_history = lambda past, is_pad: banks.append(real(past, is_pad)) or banks[-1]
    model.train()
    model(batch)
    model.eval()
    model(batch)
    dropped, kept = banks[0].count == 0, banks[1].count
    assert 0.43 < float(dropped.float().mean()) < 0.57  # 0.5 of 400 windows, within 3 sigma
    assert torch.equal(banks[0].count[~dropped], kept[~dropped])  # the others keep their whole history
    assert int((kept == 0).sum()) == 0  # no dropout outside training
    with pytest.raises(ValueError, match="bank_dropout must lie in"):
        tiny_cfg(bank_dropout=1.0)
    with pytest.raises(ValueError, match="bank_dropout needs the memory bank"):
        tiny_cfg(bank_dropout=0.5, use_bank=False)


def test_bank_similarity_merges_the_most_similar_adjacent_pair():
    bank = MemoryBank(1, 3, 2, "similarity")
    for v in ([1.0, 0.0], [0.0, 1.0], [0.1, 1.0]):
        bank.insert(torch.tensor([v]))
    bank.insert(torch.tensor([[-1.0, 0.0]]))  # full: pair (1, 2) is the most similar and is averaged
    np.testing.assert_allclose(bank.entries[0].numpy(), [[1, 0], [0.05, 1], [-1, 0]], atol=1e-6)
    assert bank.count.tolist() == [3]


def test_bank_fifo_random_capacity_and_per_sample_independence():
    fifo = MemoryBank(2, 3, 1, "fifo")
    for k in range(5):
        fifo.insert(torch.tensor([[float(k)], [10.0 + k]]), valid=torch.tensor([True, k < 2]))
    assert fifo.entries[0, :, 0].tolist() == [2, 3, 4] and fifo.count.tolist() == [3, 2]
    assert fifo.entries[1, :2, 0].tolist() == [10, 11]  # the other sample is untouched by sample 0
    rnd = MemoryBank(1, 3, 1, "random", generator=torch.Generator().manual_seed(0))
    for k in range(10):
        rnd.insert(torch.tensor([[float(k)]]))
        assert rnd.count.item() == min(k + 1, 3)
    kept = rnd.entries[0, :, 0].tolist()
    assert kept == sorted(kept) and kept[-1] == 9.0  # order kept, newest always in
    # batch of one equals the same sample inside a batch of three
    x = torch.randn(3, 7, 4)
    valid = torch.ones(3, 7, dtype=torch.bool)
    big, one = MemoryBank(3, 4, 4), MemoryBank(1, 4, 4)
    big.extend(x, valid)
    one.extend(x[1:2], valid[1:2])
    torch.testing.assert_close(big.entries[1], one.entries[0])
    big.reset(torch.tensor([True, False, False]))
    assert big.count.tolist() == [0, 4, 4]


def test_bank_sees_no_future_ground_truth():
    """The official code fills the bank with the chunk being predicted; ours only with earlier actions."""
    cfg = tiny_cfg()
    demos = fake_demos()
    norm, data, batch = batch_for(cfg, demos)
    # the past-action window ends strictly before the step whose chunk is predicted
    w = data.windows.get(np.arange(len(data)))
    t = data.windows.index
    actions = norm.normalize("action", torch.as_tensor(demos.data["action"])).numpy()
    for i in range(len(t)):
        real = ~w["past_action_is_pad"][i]
        np.testing.assert_array_equal(w["past_action"][i][real], actions[t[i] - real.sum(): t[i]])
    model = HGARModel(cfg, text_dim=8)
    bank = model.bank_from_history(batch["past_action"], batch["past_action_is_pad"])
    changed = dict(batch, action=torch.rand_like(batch["action"]))  # another future: the same bank
    again = model.bank_from_history(changed["past_action"], changed["past_action_is_pad"])
    torch.testing.assert_close(bank.entries, again.entries)


def test_sampler_log_prob_matches_a_direct_gaussian():
    sched = NoiseSchedule(20)
    x_t, eps = torch.randn(3, 4, 2), torch.randn(3, 4, 2)
    mean, std = sched.step(eps, x_t, t=10, t_prev=9, eta=1.0)
    x = mean + std * torch.randn_like(mean)
    direct = torch.distributions.Normal(mean, std).log_prob(x).flatten(1).sum(1)
    torch.testing.assert_close(log_prob(x, mean, std), direct)
    a = sched.sample(lambda x, t: torch.zeros_like(x), (2, 3), 5, generator=torch.Generator().manual_seed(1))
    b = sched.sample(lambda x, t: torch.zeros_like(x), (2, 3), 5, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a, b)
    assert sched.timesteps(5)[0] == 19 and sched.timesteps(5)[-1] == 0
    abar = sched.alphas_cumprod
    assert abar[0] > 0.99 and abar[-1] < 1e-3 and torch.all(abar[1:] < abar[:-1])


def test_save_load_round_trip_and_refusals(tmp_path):
    cfg = tiny_cfg()
    norm, _, _ = batch_for(cfg)
    policy = HGARPolicy(cfg, norm)
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = HGARPolicy.from_pretrained(tmp_path / "ckpt", env_id="HGAR-PushT-v0")
    for (k, a), (_, b) in zip(policy.state_dict().items(), loaded.state_dict().items()):
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=k)
    obs = np.random.default_rng(0).uniform(50, 450, 20)
    policy.seed(0), loaded.seed(0)
    np.testing.assert_array_equal(policy.eval().predict_action_chunk(obs), loaded.predict_action_chunk(obs))
    with pytest.raises(ValueError, match="trained on HGAR-PushT-v0, not HGAR-PushT-M-v0"):
        HGARPolicy.from_pretrained(tmp_path / "ckpt", env_id="HGAR-PushT-M-v0")
    with pytest.raises(ValueError, match="observation has 5 numbers; this policy takes 20"):
        loaded.select_action(np.zeros(5))
    (tmp_path / "ckpt" / "model.safetensors").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="model.safetensors: unreadable weights"):
        HGARPolicy.from_pretrained(tmp_path / "ckpt")
    with pytest.raises(FileNotFoundError, match="missing config.json"):
        HGARPolicy.from_pretrained(tmp_path)


def test_policy_chunks_replans_and_resets_per_env():
    cfg = tiny_cfg()
    norm, _, _ = batch_for(cfg)
    policy = HGARPolicy(cfg, norm).eval()
    calls = []
    real = policy._predict_chunks
    policy._predict_chunks = lambda envs: calls.append(list(envs)) or real(envs)
    obs = np.random.default_rng(0).uniform(50, 450, (3, 20))
    for k in range(2 * cfg.n_action_steps):
        action = policy.select_action(obs, episode_start=np.array([k == 0] * 3))
        assert action.shape == (3, 2)
    assert calls == [[0, 1, 2], [0, 1, 2]]  # one call per Ta steps, for all envs together
    assert policy.loop.bank.count.tolist() == [1, 1, 1]  # the first executed chunk entered each bank
    policy.select_action(obs, episode_start=np.array([False, True, False]))
    assert policy.loop.bank.count.tolist() == [2, 0, 2] and calls[-1] == [0, 1, 2]


def test_lowdim_obs_matches_the_envs_keypoints_observation():
    """Training's low-dim vector is exactly what the env's ``keypoints`` obs_type gives, PushT-M included."""
    import gymnasium as gym
    from hgar_env import make_expert
    from hgar_env.data import collect
    from hgar_policy.data import lowdim_obs

    for env_id, size in (("HGAR-PushT-v0", 20), ("HGAR-PushT-M-v0", 38)):
        arrays, _ = collect.record_episode(gym.make(env_id, obs_type="pixels_agent_pos"), make_expert(env_id), seed=4)
        env = gym.make(env_id, obs_type="keypoints")
        obs, _ = env.reset(seed=4)
        vec = lowdim_obs(arrays)
        assert vec.shape[1] == size
        np.testing.assert_allclose(vec[0], obs, atol=1e-9)
        obs, *_ = env.step(arrays["action"][0])
        np.testing.assert_allclose(vec[1], obs, atol=1e-9)


def test_a_lowdim_policy_given_a_dict_observation_says_what_it_takes():
    cfg = tiny_cfg()
    norm, _, _ = batch_for(cfg)
    policy = HGARPolicy(cfg, norm).eval()
    obs = {"pixels": np.zeros((96, 96, 3), np.uint8), "agent_pos": np.array([100.0, 100.0])}
    with pytest.raises(ValueError, match=r"takes obs_type 'keypoints' observations of HGAR-PushT-v0 \(an array of 20 "
                                         r"numbers\), got a dict with keys \['agent_pos', 'pixels'\]"):
        policy.select_action(obs, episode_start=True)


def test_checkpoint_files_get_the_usual_permissions(tmp_path):
    import os

    cfg = tiny_cfg()
    norm, _, _ = batch_for(cfg)
    HGARPolicy(cfg, norm).save_pretrained(tmp_path / "ckpt")
    umask = os.umask(0)
    os.umask(umask)
    for name in ("config.json", "model.safetensors", "normalizer.safetensors"):
        assert (tmp_path / "ckpt" / name).stat().st_mode & 0o777 == 0o666 & ~umask, name


def test_a_config_written_before_the_rename_of_train_steps_still_loads():
    import json

    from hgar_policy.config import HGARConfig

    cfg = HGARConfig(obs_mode="lowdim", diffusion_steps=50, sample_steps=5)
    old = json.loads(cfg.to_json())
    old["train_steps"] = old.pop("diffusion_steps")
    assert HGARConfig.from_json(json.dumps(old)) == cfg
