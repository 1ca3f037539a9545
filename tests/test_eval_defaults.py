"""``hgar eval`` at its defaults (videos and the prediction report included) on a tiny checkpoint of every
task family and observation mode, and a failing report that still keeps the episodes."""

import csv
import json

import numpy as np
import pytest
import torch

from hgar_app.cli import main as hgar
from hgar_policy.config import preset
from hgar_policy.evaluation import report
from hgar_policy.normalize import Normalizer
from hgar_policy.policy import HGARPolicy

TINY = dict(width=32, depth=1, heads=2, head_width=32, head_depth=1, sample_steps=2, bank_size=4)
ALOHA = dict(env_id="HGAR-AlohaMouse-v0", agent_pos_dim=7, action_dim=7, instructions=("mouse",))


def _checkpoint(path, obs_mode, lowdim_dim=20, **kw):
    cfg = preset("tiny", obs_mode=obs_mode, lowdim_dim=lowdim_dim, **{"instructions": ("push",), **TINY, **kw})
    lo, hi = (-1.0, 1.0) if cfg.env_id.startswith("HGAR-Aloha") else (0.0, 512.0)
    stats = {"action": np.stack([np.full(cfg.action_dim, lo), np.full(cfg.action_dim, hi)]),
             "agent_pos": np.stack([np.full(cfg.agent_pos_dim, lo), np.full(cfg.agent_pos_dim, hi)]),
             "obs": np.stack([np.full(lowdim_dim, lo), np.full(lowdim_dim, hi)])}
    torch.manual_seed(0)
    return HGARPolicy(cfg, Normalizer.fit(stats)).save_pretrained(path)


CHECKPOINTS = {
    "pusht-lowdim": dict(obs_mode="lowdim"),
    "pusht-pixels": dict(obs_mode="pixels", image_size=32, patch_size=2),
    "pusht-m-lowdim": dict(obs_mode="lowdim", lowdim_dim=38, env_id="HGAR-PushT-M-v0"),
    "pusht-m-pixels-goal-image": dict(obs_mode="pixels", image_size=32, patch_size=2, env_id="HGAR-PushT-M-v0",
                                      cameras=("pixels", "goal_pixels")),
    "aloha-mouse-lowdim": dict(obs_mode="lowdim", lowdim_dim=14, state_keys=("agent_pos", "environment_state"), **ALOHA),
    "aloha-mouse-pixels": dict(obs_mode="pixels", image_size=32, patch_size=2,
                               cameras=("pixels_top", "pixels_left_wrist"), **ALOHA),
    # the keypoint encoder (issue 51): both cameras' centre crops
    "aloha-mouse-pixels-keypoints": dict(obs_mode="pixels", image_size=32, patch_size=2, encoder="keypoints", keypoints=4,
                                         crop_size=28, cameras=("pixels_top", "pixels_left_wrist"), **ALOHA),
}


@pytest.mark.parametrize("name", CHECKPOINTS)
def test_eval_at_its_defaults_writes_episodes_videos_and_the_prediction_report(name, tmp_path, capsys):
    ckpt = _checkpoint(tmp_path / "checkpoint", **CHECKPOINTS[name])
    out = tmp_path / "eval"
    # the defaults, but for how many episodes and how long: 3 videos asked, 2 episodes played
    assert hgar(["eval", "--policy", str(ckpt), "--episodes", "2", "--max-steps", "24", "--out", str(out),
                 "--no-progress"]) == 0, capsys.readouterr().err
    results = json.loads((out / "results.json").read_text())
    assert results["videos"] == ["videos/seed_100000.gif", "videos/seed_100001.gif"]
    assert all((out / v).stat().st_size > 0 for v in results["videos"])
    with open(out / "episodes.csv", newline="") as f:
        assert [int(r["seed"]) for r in csv.DictReader(f)] == [100000, 100001]
    rows = results["prediction"]["per_offset"]
    cfg = HGARPolicy.from_pretrained(ckpt).cfg
    assert [r["offset"] for r in rows] == list(cfg.future_offsets)
    summary = (out / "summary.md").read_text()
    if cfg.obs_mode == "pixels":
        assert all(np.isfinite(r["psnr_db"]) and -1 <= r["ssim"] <= 1 for r in rows)
    else:
        assert all(r["rmse" if cfg.state_keys else "rmse_px"] > 0 for r in rows)
    if cfg.state_keys and cfg.obs_mode == "lowdim":  # ALOHA's state vector: no picture, and a line saying why
        assert not (out / "prediction.png").exists() and "No prediction picture" in summary
    else:
        assert (out / "prediction.png").stat().st_size > 0 and "prediction.png" in summary


def test_a_failing_video_still_leaves_the_episodes_written(tmp_path, monkeypatch):
    ckpt = _checkpoint(tmp_path / "checkpoint", **CHECKPOINTS["aloha-mouse-lowdim"])

    def broken(*args):
        raise RuntimeError("no video writer")

    monkeypatch.setattr(report, "write_video", broken)
    out = tmp_path / "eval"
    with pytest.raises(RuntimeError, match="no video writer"):
        hgar(["eval", "--policy", str(ckpt), "--episodes", "2", "--max-steps", "10", "--out", str(out), "--no-progress"])
    results = json.loads((out / "results.json").read_text())
    assert results["report_error"] == "RuntimeError: no video writer" and len(results["episodes"]) == 2
    with open(out / "episodes.csv", newline="") as f:
        assert len(list(csv.DictReader(f))) == 2
    assert "failed: RuntimeError: no video writer" in (out / "summary.md").read_text()
