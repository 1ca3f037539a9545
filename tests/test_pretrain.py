"""``hgar pretrain``: a short run writes a loadable checkpoint, resume is exact, DDP runs on 2 CPUs."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from hgar_env.data import dataset
from hgar_policy.policy import HGARPolicy
from hgar_policy.train import TrainArgs, train

SMALL = dict(batch_size=8, warmup=2, val_every=4, progress=False)


@pytest.fixture(scope="module")
def demo_path(tmp_path_factory):
    """Three short PushT-shaped episodes with images."""
    rng = np.random.default_rng(0)
    episodes = []
    for n in (30, 24, 36):
        t = np.arange(n, dtype=np.float64)
        state = np.stack([100 + 3 * t, 200 + t, 250 + 0 * t, 260 + 0 * t, 0.5 + 0 * t], axis=1)
        episodes.append({
            "img": rng.integers(0, 255, (n, 96, 96, 3), dtype=np.uint8),
            "state": state,
            "keypoint": rng.uniform(50, 450, (n, 9, 2)),
            "action": (state[:, :2] + 5).astype(np.float32),
            "reward": np.zeros(n),
        })
    meta = {"episode_seeds": np.arange(3), "episode_instruction": np.zeros(3, np.int64)}
    path = tmp_path_factory.mktemp("demos") / "d.zarr"
    return dataset.write(path, episodes, meta, {"env_id": "HGAR-PushT-v0", "instructions": ["push"]})


def test_short_run_writes_a_loadable_checkpoint(demo_path, tmp_path):
    result = train(TrainArgs(data=str(demo_path), out=str(tmp_path / "run"), steps=4, **SMALL))
    assert result["steps"] == 4 and np.isfinite(result["val/action_l2"])
    best = HGARPolicy.from_pretrained(tmp_path / "run" / "best")  # the best validation's policy, beside the last
    assert best.cfg == HGARPolicy.from_pretrained(tmp_path / "run" / "checkpoint").cfg
    # while the best is the last, best/ shares the checkpoint's files: no space
    assert (tmp_path / "run" / "best" / "model.safetensors").stat().st_ino == \
        (tmp_path / "run" / "checkpoint" / "model.safetensors").stat().st_ino
    policy = HGARPolicy.from_pretrained(tmp_path / "run" / "checkpoint", env_id="HGAR-PushT-v0")
    assert policy.predict_action_chunk(np.full(20, 200.0)).shape == (16, 2)
    assert (tmp_path / "run" / "log.csv").read_text().startswith("step,time/elapsed_s,train/loss")


def test_pixels_run_trains_its_vae_first(demo_path, tmp_path, capsys):
    result = train(TrainArgs(data=str(demo_path), out=str(tmp_path / "pix"), obs_mode="pixels", steps=2, vae_steps=3,
                             vae_batch_size=4, **SMALL))
    assert np.isfinite(result["vae/rec_mse"])
    said = [line for line in capsys.readouterr().err.splitlines() if line.startswith("hgar pretrain: ")]
    # without progress bars too, each set-up stage says that it starts and ends, in order
    assert [line.split(":")[1].split()[0] for line in said] == ["stage", "stage", "encoding", "encoded"]
    assert "3 steps" in said[0] and f"{result['vae/rec_mse']:.4g}" in said[1]
    policy = HGARPolicy.from_pretrained(tmp_path / "pix" / "checkpoint")
    assert float(policy.vae.latent_scale) != 1.0
    obs = {"pixels": np.zeros((96, 96, 3), np.uint8), "agent_pos": np.array([100.0, 100.0])}
    assert policy.select_action(obs, episode_start=True).shape == (2,)
    with pytest.raises(ValueError, match="pixels_agent_pos"):
        policy.select_action(np.zeros(20))


def test_mask_ratio_min_sets_how_many_future_tokens_training_hides(demo_path, tmp_path, monkeypatch):
    from hgar_policy.model import HGARModel

    real, hidden = HGARModel.encode, []

    def spy(self, obs_tokens, text, agent_pos=None, future_tokens=None, future_mask=None, hide_agent=None):
        if future_mask is not None:
            hidden.append(future_mask.float().mean().item())
        return real(self, obs_tokens, text, agent_pos, future_tokens, future_mask, hide_agent)

    monkeypatch.setattr(HGARModel, "encode", spy)
    common = dict(data=str(demo_path), obs_mode="pixels", steps=3, vae_steps=2, vae_batch_size=4, patch_size=2, **SMALL)
    train(TrainArgs(out=str(tmp_path / "all"), mask_ratio_min=1.0, **common))
    assert HGARPolicy.from_pretrained(tmp_path / "all" / "checkpoint").cfg.mask_ratio_min == 1.0
    assert hidden == [1.0] * 3  # every future token of every window hidden, as at inference
    hidden.clear()
    train(TrainArgs(out=str(tmp_path / "mar"), **common))  # the default: a share in [0.7, 1] per window
    assert HGARPolicy.from_pretrained(tmp_path / "mar" / "checkpoint").cfg.mask_ratio_min == 0.7
    assert len(hidden) == 3 and all(0.5 < h < 1.0 for h in hidden)
    with pytest.raises(ValueError, match=r"--mask-ratio-min must be in \(0, 1\], got 0"):
        TrainArgs(out=str(tmp_path / "bad"), mask_ratio_min=0.0, **common)


def test_ctrl_c_saves_a_resumable_state_and_resume_equals_an_uninterrupted_run(demo_path, tmp_path, monkeypatch):
    import signal

    from safetensors.torch import load_file

    import hgar_policy.train as train_module

    args = dict(data=str(demo_path), steps=8, **SMALL)  # validations and checkpoints at steps 4 and 8
    train(TrainArgs(out=str(tmp_path / "straight"), **args))
    real, calls = train_module._Trainer.train_step, []

    def ctrl_c_in_step_6(self):  # Ctrl-C arrives while step 6 runs, before any periodic checkpoint would
        calls.append(1)
        if len(calls) == 6:
            signal.raise_signal(signal.SIGINT)
        return real(self)

    monkeypatch.setattr(train_module._Trainer, "train_step", ctrl_c_in_step_6)
    with pytest.raises(KeyboardInterrupt, match="resumable checkpoint at step 6 of 8"):
        train(TrainArgs(out=str(tmp_path / "resumed"), **args))
    monkeypatch.setattr(train_module._Trainer, "train_step", real)
    state = torch.load(tmp_path / "resumed" / "checkpoint" / "train_state.pt", weights_only=True)
    assert int(state["step"]) == 6  # the step that was running finished, then was saved
    train(TrainArgs(out=str(tmp_path / "resumed"), resume=True, **args))
    a = torch.load(tmp_path / "straight" / "checkpoint" / "train_state.pt", weights_only=True)
    b = torch.load(tmp_path / "resumed" / "checkpoint" / "train_state.pt", weights_only=True)
    assert int(b["step"]) == 8
    for k in a["policy"]:
        torch.testing.assert_close(a["policy"][k], b["policy"][k], rtol=0, atol=0, msg=f"policy.{k}")
    ema_a, ema_b = (load_file(tmp_path / run / "checkpoint" / "model.safetensors") for run in ("straight", "resumed"))
    for k in ema_a:
        torch.testing.assert_close(ema_a[k], ema_b[k], rtol=0, atol=0, msg=f"ema.{k}")
    # the log reads as one run: one header, each logged step once
    steps = {run: [r.split(",")[0] for r in (tmp_path / run / "log.csv").read_text().splitlines()]
             for run in ("straight", "resumed")}
    assert steps["resumed"] == steps["straight"] == ["step", "4", "8"]


def test_a_resume_accepts_another_spelling_of_the_same_data_path_and_refuses_another_file(tmp_path, monkeypatch):
    from hgar_policy.runs import start_run

    (tmp_path / "a.zarr").mkdir()
    (tmp_path / "b.zarr").mkdir()
    (tmp_path / "run" / "checkpoint").mkdir(parents=True)
    (tmp_path / "run" / "checkpoint" / "state.pt").write_bytes(b"")
    (tmp_path / "run" / "run.json").write_text(json.dumps({"args": {"data": "a.zarr", "steps": 4}}))
    monkeypatch.chdir(tmp_path)  # the run was started here with a relative path
    start_run(tmp_path / "run", {"data": str(tmp_path / "a.zarr"), "steps": 4}, "state.pt", True, False, set())
    with pytest.raises(ValueError, match="other settings .*data 'a.zarr' -> '.*b.zarr'"):
        start_run(tmp_path / "run", {"data": str(tmp_path / "b.zarr"), "steps": 4}, "state.pt", True, False, set())


def test_a_run_directory_is_continued_or_replaced_never_silently_restarted(demo_path, tmp_path):
    args = dict(data=str(demo_path), out=str(tmp_path / "run"), steps=4, **SMALL)
    train(TrainArgs(**args))
    before = (tmp_path / "run" / "checkpoint" / "model.safetensors").read_bytes()
    with pytest.raises(ValueError, match="already holds a run; pass --resume to continue it or --overwrite"):
        train(TrainArgs(**args))
    assert (tmp_path / "run" / "checkpoint" / "model.safetensors").read_bytes() == before  # untouched
    with pytest.raises(ValueError, match="other settings .*batch_size 8 -> 4"):
        train(TrainArgs(**{**args, "batch_size": 4, "resume": True}))
    train(TrainArgs(**{**args, "overwrite": True}))
    rows = (tmp_path / "run" / "log.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows] == ["step", "4"]  # the replaced run's rows are gone
    with pytest.raises(ValueError, match="nothing to resume"):
        train(TrainArgs(**{**args, "out": str(tmp_path / "empty"), "resume": True}))


def test_log_keeps_one_header_and_drops_rows_after_the_resumed_checkpoint(tmp_path):
    from hgar_policy.runs import open_log

    log = tmp_path / "log.csv"
    log.write_text("step,loss\n50,1.0\n100,0.9\nstep,loss\n150,0.8\n")  # an old run's second header
    f, writer = open_log(log, ["step", "loss"], resume_at=100)
    writer.writerow([150, 0.7])
    f.close()
    assert log.read_text().splitlines() == ["step,loss", "50,1.0", "100,0.9", "150,0.7"]
    f, _ = open_log(log, ["step", "loss"], resume_at=None)
    f.close()
    assert log.read_text().splitlines() == ["step,loss"]



def test_a_resumed_run_s_clock_goes_on_from_its_last_kept_row(demo_path, tmp_path):
    from hgar_policy.runs import logged_seconds

    log = tmp_path / "log.csv"
    log.write_text("step,time/elapsed_s,loss\n50,12.5,1.0\n100,30.0,0.9\n150,41.0,0.8\n")
    assert logged_seconds(log, 100) == 30.0  # the row of the checkpoint being resumed, not the later one
    assert logged_seconds(log, 10) == 0.0 and logged_seconds(tmp_path / "none.csv", 100) == 0.0
    args = dict(data=str(demo_path), out=str(tmp_path / "run"), **SMALL)
    train(TrainArgs(steps=4, **args))
    rows = (tmp_path / "run" / "log.csv").read_text().splitlines()
    first = rows[1].split(",")
    first[1] = "1000.0"  # as if the first 4 steps had taken 1000 s
    (tmp_path / "run" / "log.csv").write_text("\n".join([rows[0], ",".join(first)]) + "\n")
    train(TrainArgs(steps=8, resume=True, **args))
    elapsed = [float(r.split(",")[1]) for r in (tmp_path / "run" / "log.csv").read_text().splitlines()[1:]]
    assert elapsed[0] == 1000.0 and elapsed[1] > 1000.0


def test_init_copies_a_checkpoint_and_widens_its_observation_layers(tmp_path):
    """A PushT policy (20 observation dims) started into a PushT-M one (38: the goal's keypoints too): the
    extra inputs start at zero weight, so with them at 0 after normalising, the new policy acts as the old."""
    from hgar_policy.config import preset
    from hgar_policy.normalize import Normalizer
    from hgar_policy.train import init_weights

    def policy(dim, env_id):
        cfg = preset("tiny", obs_mode="lowdim", width=32, depth=1, heads=2, head_width=32, head_depth=1, sample_steps=4,
                     bank_size=4, instructions=("push",), lowdim_dim=dim, env_id=env_id)
        obs = np.stack([np.zeros(dim), np.r_[np.full(20, 512.0), np.zeros(dim - 20)]])  # the extra dims constant
        stats = {"action": np.array([[0.0, 0.0], [512.0, 512.0]]), "agent_pos": np.array([[0.0, 0.0], [512.0, 512.0]]),
                 "obs": obs}
        return HGARPolicy(cfg, Normalizer.fit(stats)).eval()

    torch.manual_seed(0)
    old = policy(20, "HGAR-PushT-v0")
    old.save_pretrained(tmp_path / "pusht")
    torch.manual_seed(1)
    new = policy(38, "HGAR-PushT-M-v0")
    init_weights(new, tmp_path / "pusht")
    w_old, w_new = old.net.obs_proj.weight, new.net.obs_proj.weight
    assert torch.equal(w_new[:, :20], w_old) and not w_new[:, 20:].any()
    obs = np.random.default_rng(0).uniform(0, 512, 20)
    torch.manual_seed(2)
    a = old.predict_action_chunk(obs)
    torch.manual_seed(2)
    b = new.predict_action_chunk(np.r_[obs, np.zeros(18)])
    np.testing.assert_allclose(a, b, atol=1e-4)
    with pytest.raises(ValueError, match=r"is \(32, 38\) there and \(32, 20\) here"):
        init_weights(policy(20, "HGAR-PushT-v0"), _saved(new, tmp_path / "pushtm"))
    with pytest.raises(FileNotFoundError, match="not an H-GAR checkpoint"):
        init_weights(new, tmp_path / "nothing")


def _saved(policy, path):
    policy.save_pretrained(path)
    return path

def test_ddp_two_processes_on_cpu(demo_path, tmp_path):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "hgar_app.cli", "pretrain", "--data", str(demo_path), "--out", str(tmp_path / "ddp"), "--steps", "2",
           "--batch-size", "4", "--warmup", "1", "--val-every", "2", "--no-progress"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert HGARPolicy.from_pretrained(tmp_path / "ddp" / "checkpoint") is not None


def test_the_trainer_state_does_not_repeat_the_checkpoints_weights(demo_path, tmp_path):
    train(TrainArgs(data=str(demo_path), out=str(tmp_path / "run"), steps=4, **SMALL))
    state = torch.load(tmp_path / "run" / "checkpoint" / "train_state.pt", weights_only=True)
    assert "ema" not in state  # the EMA weights are model.safetensors, read back on --resume
    assert set(state) == {"policy", "optim", "sched", "torch_rng", "numpy_rng", "step", "best_val"}


def test_each_preset_brings_its_optimiser_settings_and_flags_override_them():
    tiny, paper = TrainArgs(data="d.zarr", task="pusht"), TrainArgs(data="d.zarr", task="pusht", preset="paper")
    assert (tiny.lr, tiny.weight_decay, tiny.warmup) == (3e-4, 1e-6, 500)
    assert (paper.lr, paper.weight_decay, paper.warmup) == (1e-4, 0.02, 1000)  # UVA's, which H-GAR's code extends
    assert TrainArgs(data="d.zarr", task="pusht", preset="paper", lr=5e-5).lr == 5e-5


def test_the_bank_options_reach_the_checkpoint_s_config_and_refuse_an_ablation_without_a_bank(demo_path, tmp_path):
    for ablation in ("iaar-no-bank", "gos-only", "no-gos-no-iaar"):
        for flag, value in (("bank_dropout", 0.5), ("bank_strategy", "fifo"), ("bank_size", 8)):
            with pytest.raises(ValueError, match=f"--{flag.replace('_', '-')} needs a memory bank, which --ablation "
                                                 f"{ablation} has not"):
                TrainArgs(data="d.zarr", task="pusht", ablation=ablation, **{flag: value})
    with pytest.raises(ValueError, match=r"--bank-dropout must be in \[0, 1\), got 1.0"):
        TrainArgs(data="d.zarr", task="pusht", bank_dropout=1.0)
    with pytest.raises(ValueError, match="--bank-size must be at least 2, got 1"):
        TrainArgs(data="d.zarr", task="pusht", bank_size=1)
    out = tmp_path / "run"
    train(TrainArgs(data=str(demo_path), out=str(out), steps=2, bank_dropout=0.25, bank_strategy="fifo", bank_size=8,
                    **SMALL))
    cfg = HGARPolicy.from_pretrained(out / "checkpoint").cfg
    assert (cfg.bank_dropout, cfg.bank_strategy, cfg.bank_size) == (0.25, "fifo", 8)
    # over an ablation's bank: bank-64 with --bank-strategy fifo keeps its size
    train(TrainArgs(data=str(demo_path), out=str(tmp_path / "run64"), steps=1, ablation="bank-64", bank_strategy="fifo",
                    **SMALL))
    cfg = HGARPolicy.from_pretrained(tmp_path / "run64" / "checkpoint").cfg
    assert (cfg.bank_strategy, cfg.bank_size) == ("fifo", 64)


def test_bank_dropout_defaults_to_its_task_s_measured_share_where_a_bank_is_kept():
    from hgar_policy.config import ABLATIONS
    from hgar_policy.train import BANK_DROPOUT

    assert BANK_DROPOUT == {"pusht-m": 0.5, "aloha-placement": 0.5, "aloha-drawer": 0.5}
    for ablation, modules in ABLATIONS.items():
        keeps_bank = modules.get("use_iaar", True) and modules.get("use_bank", True)
        for task in ("pusht-m", "HGAR-AlohaDrawer-v0", "pusht", "aloha-towel"):
            expected = 0.5 if keeps_bank and task in ("pusht-m", "HGAR-AlohaDrawer-v0") else 0.0
            assert TrainArgs(data="d.zarr", task=task, ablation=ablation).bank_dropout == expected, (task, ablation)
    assert TrainArgs(data="d.zarr", task="aloha-drawer", bank_dropout=0).bank_dropout == 0  # the paper's training


def test_the_ema_starts_at_the_trained_weights_and_warms_up_to_its_decay(demo_path, tmp_path):
    from safetensors.torch import load_file

    from hgar_policy.train import ema_decay
    assert ema_decay(0, 0.999) == 0.0 and 0.98 < ema_decay(463, 0.999) < 0.99
    assert ema_decay(9_998, 0.999) < 0.999 == ema_decay(9_999, 0.999) == ema_decay(50_000, 0.999)
    train(TrainArgs(data=str(demo_path), out=str(tmp_path / "run"), steps=1, **SMALL))
    trained = torch.load(tmp_path / "run" / "checkpoint" / "train_state.pt", weights_only=True)["policy"]
    ema = load_file(tmp_path / "run" / "checkpoint" / "model.safetensors")
    for name, weight in ema.items():  # after one step the average is the trained weights, nothing of the initialisation
        torch.testing.assert_close(weight, trained[name], rtol=0, atol=0, msg=name)


def test_log_every_sets_the_rows_of_the_log_and_a_validation_adds_its_own(demo_path, tmp_path):
    train(TrainArgs(data=str(demo_path), out=str(tmp_path / "run"), **{**SMALL, "steps": 7, "val_every": 3,
                                                                        "log_every": 2}))
    rows = (tmp_path / "run" / "log.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows] == ["step", "2", "3", "4", "6", "7"]
    with pytest.raises(ValueError, match="--log-every must be at least 1, got 0"):
        TrainArgs(data=str(demo_path), log_every=0)
