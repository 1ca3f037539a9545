"""hgar quickstart runs every stage, writes its report, and reuses what is already there."""

from hgar_cli import main as hgar


def test_quickstart_smoke_budget_runs_and_resumes(tmp_path, capsys):
    assert hgar(["quickstart", "--budget", "smoke", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "under a minute on a 2-core CPU" in out and "[6/6] write the report" in out
    report = (tmp_path / "pusht" / "report.md").read_text()
    assert "| pretrained (imitation) |" in report and "| fine-tuned (DPPO) |" in report
    assert "![pretrain_loss](pretrain_loss.png)" in report and "eval_pretrained/prediction.png" in report
    assert (tmp_path / "pusht" / "finetune" / "checkpoint" / "config.json").exists()
    # a second run finds every stage done
    assert hgar(["quickstart", "--budget", "smoke", "--out", str(tmp_path)]) == 0
    again = capsys.readouterr().out
    assert again.count("already there, reused") == 5
    assert hgar(["quickstart", "--task", "pushy", "--budget", "smoke", "--out", str(tmp_path)]) == 2
