"""Every example runs, on tiny budgets."""

import json
import runpy
import sys
from pathlib import Path


EXAMPLES = Path(__file__).parents[1] / "examples"


def run_example(name, *args, monkeypatch):
    monkeypatch.setattr(sys, "argv", [name, *args])
    runpy.run_path(str(EXAMPLES / name), run_name="__main__")


def test_rollout(tmp_path, monkeypatch, capsys):
    run_example("rollout.py", "--task", "pusht-m", "--seed", "3", "--out", str(tmp_path / "strip.png"), monkeypatch=monkeypatch)
    assert "pusht-m seed 3:" in capsys.readouterr().out and (tmp_path / "strip.png").stat().st_size > 0


def test_evaluate(tmp_path, monkeypatch, capsys):
    run_example("evaluate.py", "expert", "--task", "pusht", "--episodes", "2", "--out", str(tmp_path / "ev"),
                monkeypatch=monkeypatch)
    assert "HGAR-PushT-v0, 2 seeds from 100000: success" in capsys.readouterr().out
    assert (tmp_path / "ev" / "summary.md").exists()


def test_ablations(tmp_path, monkeypatch, capsys):
    run_example("ablations.py", "--ablations", "full", "bank-fifo", "--demos", "3", "--data", str(tmp_path / "d.zarr"),
                "--steps", "3", "--episodes", "1", "--max-steps", "20", "--out", str(tmp_path / "abl"),
                monkeypatch=monkeypatch)
    out = capsys.readouterr().out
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


def test_pretrain(tmp_path, monkeypatch, capsys):
    run_example("pretrain.py", "--demos", "2", "--steps", "2", "--out", str(tmp_path / "pre"), monkeypatch=monkeypatch)
    assert "pretrained 2 steps" in capsys.readouterr().out and (tmp_path / "pre" / "checkpoint" / "config.json").exists()


def test_finetune(tmp_path, monkeypatch, capsys):
    ckpt = tiny_checkpoint(tmp_path / "ckpt")
    run_example("finetune.py", str(ckpt), "--iterations", "1", "--frames-per-batch", "8", "--episodes", "1",
                "--max-steps", "16", "--out", str(tmp_path / "ft"), monkeypatch=monkeypatch)
    out = capsys.readouterr().out
    assert "before: HGAR-PushT-v0, 1 seeds" in out and "after:  HGAR-PushT-v0" in out


def test_sb3_residual(tmp_path, monkeypatch, capsys):
    ckpt = tiny_checkpoint(tmp_path / "ckpt")
    run_example("sb3_residual.py", str(ckpt), "--steps", "64", "--n-steps", "64", "--episodes", "1", "--max-steps", "16",
                monkeypatch=monkeypatch)
    assert "after 64 PPO steps" in capsys.readouterr().out


def test_sb3_ppo_pusht(monkeypatch, capsys):
    run_example("sb3_ppo_pusht.py", "--steps", "64", "--episodes", "1", "--max-steps", "16", monkeypatch=monkeypatch)
    assert "PPO on HGAR-PushT-v0 (state), 64 steps: mean score" in capsys.readouterr().out


def test_torchrl_rollout(tmp_path, monkeypatch, capsys):
    ckpt = tiny_checkpoint(tmp_path / "ckpt")
    run_example("torchrl_rollout.py", str(ckpt), "--steps", "12", monkeypatch=monkeypatch)
    assert "torchrl rollout of 12 steps on HGAR-PushT-v0" in capsys.readouterr().out


def test_aloha_expert_video(tmp_path, monkeypatch, capsys):
    run_example("aloha_expert_video.py", "--tasks", "aloha-mouse", "--size", "32", "--frames", "3", "--max-steps",
                "30", "--gif", "--out", str(tmp_path), monkeypatch=monkeypatch)
    assert "aloha-mouse seed 0: 30 steps, success False (mouse_on_pad no)" in capsys.readouterr().out
    import imageio.v3 as iio

    sheet = iio.imread(tmp_path / "aloha-mouse.png")
    assert sheet.shape == (2 * 32 + 4, 3 * 32, 3) and (tmp_path / "aloha-mouse.gif").stat().st_size > 0
