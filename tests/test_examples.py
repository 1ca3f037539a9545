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
