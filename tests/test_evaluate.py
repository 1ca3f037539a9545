"""hgar eval: determinism across vector envs, exact counts, the expert's own figures, reports, bad input."""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch

import hgar_env
from hgar_app.cli import main as hgar
from hgar_env.data.collect import record_episode
from hgar_policy.config import preset
from hgar_policy.evaluation.evaluate import evaluate, wilson
from hgar_policy.evaluation.report import compare
from hgar_policy.normalize import Normalizer
from hgar_policy.policy import HGARPolicy


def untrained_policy(obs_mode="lowdim", **kw):
    cfg = preset("tiny", obs_mode=obs_mode, width=32, depth=1, heads=2, head_width=32, head_depth=1,
                 sample_steps=2, bank_size=4, instructions=("push",), **kw)
    stats = {"action": np.array([[0.0, 0.0], [512.0, 512.0]]), "agent_pos": np.array([[0.0, 0.0], [512.0, 512.0]]),
             "obs": np.stack([np.zeros(20), np.full(20, 512.0)])}
    torch.manual_seed(0)
    return HGARPolicy(cfg, Normalizer.fit(stats)).eval()


def test_wilson_interval_matches_the_textbook_values():
    np.testing.assert_allclose(wilson(5, 10), (0.2366, 0.7634), atol=1e-4)
    np.testing.assert_allclose(wilson(0, 10), (0.0, 0.2775), atol=1e-4)
    np.testing.assert_allclose(wilson(10, 10), (0.7225, 1.0), atol=1e-4)
    for n in (2, 10, 50, 100, 1000):  # the interval holds its proportion, exactly at the ends (a plot's error bars)
        assert wilson(n, n)[1] == 1.0 and wilson(0, n)[0] == 0.0
        assert all(lo <= k / n <= hi for k in range(n + 1) for lo, hi in [wilson(k, n)])


def test_same_metrics_with_1_or_4_envs_sync_async_or_process():
    policy = untrained_policy()
    kw = dict(task="pusht", episodes=5, seed_start=100000, videos=0, progress=False, max_episode_steps=40)
    runs = [evaluate(policy, num_envs=1, **kw), evaluate(policy, num_envs=1, **kw),
            evaluate(policy, num_envs=4, vectorization="async", **kw), evaluate(policy, num_envs=2, **kw),
            evaluate(policy, num_envs=3, vectorization="process", **kw)]
    for r in runs[1:]:
        assert r["metrics"] == runs[0]["metrics"]
        assert r["episodes"] == runs[0]["episodes"]
    assert [e["seed"] for e in runs[0]["episodes"]] == list(range(100000, 100005))
    # the untrained policy does move the T on some seeds, so the comparison is not of constants
    assert len({e["ret"] for e in runs[0]["episodes"]}) > 1
    # one intra-op thread during the run (the core count would change the rounding), restored after
    threads = torch.get_num_threads()
    assert runs[0]["torch_threads"] == 1 and torch.get_num_threads() == threads


def test_recording_videos_and_predictions_does_not_change_the_episodes(tmp_path):
    # sampling the predicted frames once drew from the episode's noise stream: --videos moved outcomes
    policy = untrained_policy()
    kw = dict(task="pusht", episodes=3, seed_start=100000, num_envs=1, progress=False, max_episode_steps=40)
    plain = evaluate(policy, videos=0, **kw)
    recorded = evaluate(policy, videos=3, out=tmp_path / "rec", **kw)
    assert recorded["episodes"] == plain["episodes"]
    assert (tmp_path / "rec" / "prediction.png").exists()


def test_the_expert_through_eval_reproduces_its_own_episodes():
    seeds = list(range(4))
    r = evaluate("expert", task="pusht", episodes=4, seed_start=0, num_envs=3, videos=0, progress=False)
    env = gym.make("HGAR-PushT-v0", obs_type="pixels_agent_pos")
    for row, seed in zip(r["episodes"], seeds):
        _, own = record_episode(env, hgar_env.make_expert("pusht"), seed)
        assert (row["seed"], row["success"], row["length"]) == (seed, own["success"], own["length"])
        assert row["score"] == pytest.approx(own["score"], abs=1e-12)
    assert r["metrics"]["success_rate"] == 1.0 and r["metrics"]["terminated"] == 4


def test_random_policy_scores_near_zero_and_every_end_counts_once():
    r = evaluate("random", task="pusht", episodes=7, seed_start=100000, num_envs=3, videos=0, progress=False)
    m = r["metrics"]
    assert m["episodes"] == 7 and m["success_rate"] == 0.0 and m["score"] < 0.2
    assert m["truncated"] == 7 and m["terminated"] == 0  # every episode hit the 300-step limit, once
    assert [e["length"] for e in r["episodes"]] == [300] * 7
    assert [e["seed"] for e in r["episodes"]] == list(range(100000, 100007))
    # terminated episodes count once too: the expert's end by termination, the step limit cuts others
    r = evaluate("expert", task="pusht", episodes=5, seed_start=0, num_envs=2, videos=0, progress=False,
                 max_episode_steps=110)
    ended = [(e["terminated"], e["truncated"]) for e in r["episodes"]]
    assert all(t != u for t, u in ended) and any(t for t, _ in ended) and any(u for _, u in ended)
    assert r["metrics"]["terminated"] + r["metrics"]["truncated"] == 5


def test_run_directory_and_compare(tmp_path):
    policy = untrained_policy()
    evaluate(policy, task="pusht", episodes=2, num_envs=2, out=tmp_path / "hgar", videos=1, progress=False,
             max_episode_steps=40)
    results = json.loads((tmp_path / "hgar" / "results.json").read_text())
    assert results["policy"]["kind"] == "hgar" and len(results["policy"]["config_sha256"]) == 16
    assert results["package_versions"]["gymnasium"] == gym.__version__
    assert results["videos"] == ["videos/seed_100000.gif"] and (tmp_path / "hgar" / "videos" / "seed_100000.gif").stat().st_size > 0
    assert (tmp_path / "hgar" / "prediction.png").exists()
    offsets = [row["offset"] for row in results["prediction"]["per_offset"]]
    assert offsets == policy.cfg.future_offsets and all(row["rmse_px"] > 0 for row in results["prediction"]["per_offset"])
    lines = (tmp_path / "hgar" / "episodes.csv").read_text().splitlines()
    assert lines[0].startswith("seed,success,score") and len(lines) == 3
    assert "| success rate" in (tmp_path / "hgar" / "summary.md").read_text()
    evaluate("random", task="pusht", episodes=2, out=tmp_path / "random", videos=0, progress=False, max_episode_steps=40)
    compare([tmp_path / "hgar", tmp_path / "random"], tmp_path / "cmp", labels=["H-GAR", "random"])
    table = (tmp_path / "cmp" / "compare.md").read_text()
    assert "| H-GAR | HGAR-PushT-v0 | 2 from 100000 |" in table and (tmp_path / "cmp" / "compare.png").exists()


def _staged_run(path, successes, seed_start=200000):
    """An evaluation run directory as hgar eval writes it, for a two-stage task, from each seed's outcome."""
    n = len(successes)
    path.mkdir(parents=True)
    episodes = [{"seed": seed_start + i, "success": ok, "length": 10, "stages": {"first": True, "last": ok}}
                for i, ok in enumerate(successes)]
    rate = sum(successes) / n
    metrics = {"episodes": n, "success_rate": rate, "success_ci95": list(wilson(sum(successes), n)), "mean_length": 10.0,
               "stage_rates": {"first": 1.0, "last": rate},
               "stage_ci95": {"first": list(wilson(n, n)), "last": list(wilson(sum(successes), n))}}
    (path / "results.json").write_text(json.dumps({"env_id": "HGAR-AlohaDrawer-v0", "seeds": {"start": seed_start, "count": n},
                                                   "metrics": metrics, "episodes": episodes}))
    return path


def test_compare_counts_seed_by_seed_gains_and_losses_and_shows_stages(tmp_path):
    before = _staged_run(tmp_path / "before", [True, False, False, True, False])
    after = _staged_run(tmp_path / "after", [True, True, True, False, False])
    elsewhere = _staged_run(tmp_path / "elsewhere", [True, True, True, False, False], seed_start=100000)
    rows = (compare([before, after, elsewhere], tmp_path / "cmp") / "compare.md").read_text().splitlines()[2:5]
    cells = [[c.strip() for c in row.split("|")[1:-1]] for row in rows]
    assert cells[0][4] == "first 100% (57%-100%); last 40% (12%-77%)"
    assert [c[-1] for c in cells] == ["-", "+2 / -1", "-"]  # the same seeds only: 2 won, 1 lost
    # the same comparison again is rewritten; another one, or anything else, needs another --out
    compare([before, after, elsewhere], tmp_path / "cmp")
    with pytest.raises(ValueError, match="comparison of other runs; give another --out, or --overwrite"):
        compare([before, after], tmp_path / "cmp")
    compare([before, after], tmp_path / "cmp", overwrite=True)
    assert len((tmp_path / "cmp" / "compare.md").read_text().splitlines()) == 6
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("kept")
    with pytest.raises(ValueError, match="not a comparison"):
        compare([before, after], tmp_path / "mine", overwrite=True)
    assert (tmp_path / "mine" / "notes.txt").read_text() == "kept"


def test_pixel_policy_prediction_quality(tmp_path):
    policy = untrained_policy("pixels")
    r = evaluate(policy, task="pusht", episodes=1, out=tmp_path / "pix", videos=1, progress=False, max_episode_steps=24)
    rows = r["prediction"]["per_offset"]
    assert len(rows) == len(policy.cfg.future_offsets)
    assert all(0 < row["psnr_db"] < 60 and -1 <= row["ssim"] <= 1 for row in rows)


def test_bad_input(tmp_path, capsys):
    with pytest.raises(FileNotFoundError, match="no policy at"):
        evaluate(str(tmp_path / "missing"), task="pusht")
    assert hgar(["eval", "--policy", str(tmp_path / "missing"), "--task", "pusht", "--no-progress"]) == 2
    assert "hgar eval: no policy at" in capsys.readouterr().err
    with pytest.raises(ValueError, match="unknown task 'pushy'"):
        evaluate("random", task="pushy")

    class ThreeDim:
        action_space = gym.spaces.Box(-1, 1, (3,))

        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            return np.zeros((len(obs), 3)), None

    with pytest.raises(ValueError, match=r"actions have shape \(3,\); HGAR-PushT-v0 takes \(2,\)"):
        evaluate(ThreeDim(), task="pusht", episodes=1)
    policy = untrained_policy(extra={"demo_seeds": [0, 199]})
    with pytest.warns(UserWarning, match="lie in the range of the policy's demonstration seeds 0..199"):
        evaluate(policy, task="pusht", episodes=1, seed_start=150, videos=0, progress=False, max_episode_steps=8)
    with pytest.raises(ValueError, match="was trained on HGAR-PushT-v0, not HGAR-PushT-M-v0"):
        policy.save_pretrained(tmp_path / "ckpt")
        evaluate(tmp_path / "ckpt", task="pusht-m")


def test_any_object_with_predict_is_evaluated():
    class Centre:  # SB3's interface, on batched observations
        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            return np.full((len(obs), 2), 256.0, dtype=np.float32), None

    r = evaluate(Centre(), task="pusht", episodes=2, num_envs=2, videos=0, progress=False, max_episode_steps=20)
    assert r["metrics"]["episodes"] == 2 and r["policy"]["kind"] == "Centre"


def test_frechet_distance_and_fvd_with_a_local_torchscript_extractor(tmp_path):
    from hgar_policy.evaluation.report import frechet_distance, fvd

    rng = np.random.default_rng(0)
    a = rng.normal(size=(200, 3))
    assert frechet_distance(a, a) == pytest.approx(0.0, abs=1e-9)
    assert frechet_distance(a, a + [1.0, 2.0, 0.0]) == pytest.approx(5.0, abs=1e-9)  # same covariance: |shift|^2
    b = rng.normal(size=(200, 3)) * 2.0
    ca, cb = np.cov(a, rowvar=False), np.cov(b, rowvar=False)
    w, v = np.linalg.eigh(ca)
    root_a = v @ np.diag(np.sqrt(w)) @ v.T  # the textbook form: tr(C_a + C_b - 2 (C_a^1/2 C_b C_a^1/2)^1/2)
    w2, v2 = np.linalg.eigh(root_a @ cb @ root_a)
    want = ((a.mean(0) - b.mean(0)) ** 2).sum() + np.trace(ca + cb) - 2 * np.sqrt(np.clip(w2, 0, None)).sum()
    assert frechet_distance(a, b) == pytest.approx(want, rel=1e-9)

    class MeanColour(torch.nn.Module):  # stands in for I3D: (P, 3, T, 224, 224) -> (P, 3 T) features
        def forward(self, x):
            return x.mean(dim=(3, 4)).flatten(1)

    torch.jit.script(MeanColour()).save(str(tmp_path / "i3d.pt"))
    clips = rng.integers(0, 256, (6, 4, 16, 16, 3), dtype=np.uint8)
    assert fvd(clips, clips, tmp_path / "i3d.pt") == pytest.approx(0.0, abs=1e-6)
    assert fvd(clips, clips // 2, tmp_path / "i3d.pt") > 1.0  # darker clips: the mean features move by ~0.5 each
    (tmp_path / "bad.pt").write_bytes(b"nope")
    with pytest.raises(ValueError, match="not a TorchScript I3D"):
        fvd(clips, clips, tmp_path / "bad.pt")


def test_default_eval_directories_are_named_after_the_run_and_counts_read_right():
    from hgar_policy.evaluation.evaluate import EvalArgs
    from hgar_policy.evaluation.report import summary_line

    a = EvalArgs(policy="runs/quickstart/pusht/pretrain/checkpoint").out
    b = EvalArgs(policy="runs/quickstart/pusht-m/pretrain/checkpoint").out
    assert a == "runs/eval/quickstart-pusht-pretrain-own" and a != b
    assert EvalArgs(policy="expert", task="pusht").out == "runs/eval/expert-pusht"
    one = {"env_id": "HGAR-PushT-v0", "seeds": {"count": 1, "start": 100000},
           "metrics": {"success_ci95": [0.0, 0.79], "success_rate": 0.0, "mean_length": 300}}
    assert summary_line(one).startswith("HGAR-PushT-v0, 1 seed from 100000: success 0%")


def test_a_bank_kept_at_inference_changes_the_bank_only_and_is_recorded_apart(tmp_path):
    from hgar_policy.evaluation.evaluate import EvalArgs
    from hgar_policy.memory import MemoryBank

    policy = untrained_policy()
    assert (policy.cfg.bank_strategy, policy.cfg.bank_size) == ("similarity", 4)
    ckpt = policy.save_pretrained(tmp_path / "ckpt")
    kw = dict(task="pusht", episodes=2, videos=0, progress=False, max_episode_steps=40)
    trained = evaluate(str(ckpt), out=tmp_path / "as-trained", **kw)
    fifo = evaluate(str(ckpt), out=tmp_path / "fifo", bank_strategy="fifo", bank_size=2, **kw)
    assert trained["policy"]["bank"] == "similarity, 4" and fifo["policy"]["bank"] == "fifo, 2"
    assert trained["policy"]["config_sha256"] != fifo["policy"]["config_sha256"]
    # the checkpoint is untouched, and its card lists both evaluations of the same seeds
    assert HGARPolicy.from_pretrained(ckpt).cfg.bank_strategy == "similarity"
    rows = json.loads((ckpt / "evaluations.json").read_text())
    assert [r["bank"] for r in rows] == [None, "fifo, 2"]
    # the FIFO bank holds the last 2 chunks: the 5 chunks of a 40-step episode leave the first 3 out
    policy.keep_bank("fifo", 2)
    assert policy.cfg.bank_size == 2 and policy.loop.bank.capacity == 2 and policy.loop.bank.strategy == "fifo"
    env = gym.make("HGAR-PushT-v0", obs_type=policy.obs_type)
    obs, _ = env.reset(seed=0)
    policy.seed(0)
    inserted = []
    real_insert = MemoryBank.insert

    def spy(bank, x, valid=None):
        inserted.append(x[0].clone())
        real_insert(bank, x, valid)

    MemoryBank.insert = spy
    try:
        for t in range(41):
            obs, *_ = env.step(policy.select_action(obs, episode_start=t == 0))
    finally:
        MemoryBank.insert = real_insert
    assert len(inserted) == 5  # chunks predicted at steps 0, 8, ..., 40: the five before the last enter the bank
    torch.testing.assert_close(policy.loop.bank.entries[0], torch.stack(inserted[-2:]))
    with pytest.raises(ValueError, match="has no memory bank to change"):
        untrained_policy(use_bank=False).keep_bank("fifo", 2)
    with pytest.raises(ValueError, match="bank_strategy 'lifo' is not one of"):
        policy.keep_bank("lifo")
    with pytest.raises(ValueError, match="--bank-size must be at least 2, got 1"):
        EvalArgs(policy=str(ckpt), bank_size=1)
    assert EvalArgs(policy="runs/pretrain/x/checkpoint", bank_strategy="fifo", bank_size=16).out == \
        "runs/eval/pretrain-x-own-bank-fifo-16"
