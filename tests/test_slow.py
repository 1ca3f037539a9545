"""The long end-to-end runs the README's figures come from, marked slow: ``python -m pytest -m slow``.

Each checks that a run made as the README says lands where the README says it does (its 95 % interval
overlaps the README's), so a regression in data, model, training or evaluation shows up here. They need
the machine to themselves (the 30-minute pretraining is budgeted in minutes)."""

import json

import pytest

from hgar_app.cli import main as hgar
from hgar_policy.evaluation.evaluate import evaluate


def _overlaps(ci, lo, hi) -> bool:
    return ci[1] >= lo and ci[0] <= hi


@pytest.mark.slow
def test_the_full_quickstart_reaches_the_readmes_figure(tmp_path):
    out = tmp_path / "qs"
    assert hgar(["quickstart", "--out", str(out)]) == 0  # about 26 minutes
    before = json.loads((out / "eval_pretrained" / "results.json").read_text())["metrics"]
    after = json.loads((out / "eval_finetuned" / "results.json").read_text())["metrics"]
    # measured: 26 % (16-40 %) before fine-tuning, 72 % (58-83 %) after 180 qc iterations (docs/results.md)
    assert _overlaps(before["success_ci95"], 0.16, 0.40), before
    assert _overlaps(after["success_ci95"], 0.58, 0.83), after
    assert after["success_ci95"][0] > before["success_ci95"][1], (before, after)  # the intervals apart
    assert (out / "report.md").exists() and (out / "finetune" / "checkpoint" / "config.json").exists()


@pytest.mark.slow
def test_the_30_minute_pusht_pretraining_reaches_the_readmes_figure(tmp_path):
    data, run = tmp_path / "pusht1000.zarr", tmp_path / "pusht1000"
    assert hgar(["collect", "--task", "pusht", "--episodes", "1000", "--out", str(data), "--no-progress"]) == 0
    assert hgar(["pretrain", "--data", str(data), "--steps", "8000", "--minutes", "30", "--out", str(run),
                 "--no-progress"]) == 0
    r = evaluate(str(run / "checkpoint"), episodes=100, seed_start=200000, videos=0, progress=False)
    # the README: 65 % (55-74 %), score 0.879, on 100 seeds from 200000
    assert _overlaps(r["metrics"]["success_ci95"], 0.55, 0.74), r["metrics"]
