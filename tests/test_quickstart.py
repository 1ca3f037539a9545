"""hgar quickstart: every stage runs and writes its report; a stage is reused only under the same settings;
an interrupted quickstart resumes from its checkpoint and ends with its report."""

import signal

import pytest

from hgar_app.cli import main as hgar
from hgar_app.quickstart import QuickstartArgs


def test_smoke_budget_runs_says_so_and_reuses_its_own_stages(tmp_path, capsys):
    out = tmp_path / "qs"
    assert hgar(["quickstart", "--budget", "smoke", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "under a minute on a 2-core CPU" in printed and "[6/6] write the report" in printed
    assert "[2/6] pretrain: done in" in printed  # each stage says when it ends
    assert f"next: open {out / 'report.md'}" in printed
    report = (out / "report.md").read_text()
    assert "**A smoke run**" in report and "Its numbers mean nothing" in report
    assert "| pretrained (imitation) |" in report and "| fine-tuned (qc) |" in report  # PushT's method
    assert "![pretrain_loss](pretrain_loss.png)" in report and "eval_pretrained/prediction.png" in report
    assert "(no fine-tuning curve: the run has 1 iteration)" in report and not (out / "finetune_curve.png").exists()
    assert "episodes of at most 24 steps (the smoke budget's 24)" in report
    assert "| collect | pretrain | eval_pretrained | finetune | eval_finetuned |" in report  # minutes per stage
    card = (out / "pretrain" / "checkpoint" / "README.md").read_text()
    assert f"`hgar eval --policy {out / 'pretrain' / 'checkpoint'} --task pusht" in card  # the evaluation's command
    assert "## Next" in report and "hgar eval --policy" in report
    assert (out / "finetune" / "checkpoint" / "config.json").exists()
    # a second run finds every stage done under the same settings
    assert hgar(["quickstart", "--budget", "smoke", "--out", str(out)]) == 0
    assert capsys.readouterr().out.count("done before, reused") == 5
    assert hgar(["quickstart", "--task", "pushy", "--budget", "smoke", "--out", str(out)]) == 2


def test_a_run_made_with_other_settings_is_never_reused(tmp_path, capsys):
    # the README's order, smoke then default, lands in two directories
    assert QuickstartArgs(budget="smoke").out != QuickstartArgs().out
    out = tmp_path / "qs"
    assert hgar(["quickstart", "--budget", "smoke", "--out", str(out)]) == 0
    capsys.readouterr()
    assert hgar(["quickstart", "--out", str(out)]) == 2  # the default budget into the smoke run's directory
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "holds a quickstart with other settings (budget 'smoke' -> 'default'" in err
    assert "--overwrite" in err
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    assert hgar(["quickstart", "--budget", "smoke", "--out", str(tmp_path / "mine"), "--overwrite"]) == 2
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"  # not a quickstart: never removed


def test_ctrl_c_in_pretraining_resumes_and_ends_with_the_report(tmp_path, capsys, monkeypatch):
    import hgar_policy.train as train_module

    real, calls = train_module._Trainer.train_step, []

    def ctrl_c_at_step_2(self):
        calls.append(1)
        if len(calls) == 2:
            signal.raise_signal(signal.SIGINT)
        return real(self)

    monkeypatch.setattr(train_module._Trainer, "train_step", ctrl_c_at_step_2)
    out = tmp_path / "qs"
    assert hgar(["quickstart", "--budget", "smoke", "--out", str(out)]) == 130
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err == (f"hgar quickstart: interrupted; stage 2/6 (pretrain): saved a resumable checkpoint at step 2 of 4 "
                   f"in {out / 'pretrain' / 'checkpoint'}; run the same command again to resume")
    monkeypatch.setattr(train_module._Trainer, "train_step", real)
    calls.clear()
    assert hgar(["quickstart", "--budget", "smoke", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "[1/6] collect 3 expert demonstrations: done before, reused" in printed
    assert (out / "report.md").exists()
    log = (out / "pretrain" / "log.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in log] == ["step", "1", "2", "3", "4"]  # one header; steps 3, 4 after the resume


@pytest.mark.parametrize("task", ["pusht", "aloha-towel"])
@pytest.mark.parametrize("budget", ["default", "smoke"])
def test_expected_minutes_are_stated(task, budget):
    from hgar_app.quickstart import expected_minutes

    assert (expected_minutes(task, budget) > 15) == (budget == "default")


def test_a_qc_quickstart_on_aloha_counts_the_replay_of_its_demonstrations(monkeypatch):
    from hgar_app import quickstart
    from hgar_app.budgets import REPLAY_SECONDS

    with_replay = quickstart.expected_minutes("aloha-drawer", "default")
    monkeypatch.setitem(REPLAY_SECONDS, "HGAR-AlohaDrawer-v0", 0.0)
    assert with_replay - quickstart.expected_minutes("aloha-drawer", "default") == pytest.approx(200 * 744 / 400 / 60)


@pytest.mark.parametrize("task, algo, iterations, envs", [("pusht", "qc", 180, 16), ("pusht-m", "dppo", 20, 4),
                                                         ("aloha-towel", "dppo", 10, 4), ("aloha-mouse", "qc", 120, 16),
                                                         ("aloha-drawer", "qc", 90, 16)])
def test_the_quickstart_fine_tunes_with_its_tasks_winning_method_at_its_budget(tmp_path, task, algo, iterations, envs):
    from hgar_app.quickstart import stage_args

    _, ft, _ = stage_args(task, "default", tmp_path)
    assert (ft.algo, ft.iterations, ft.num_envs, ft.frames_per_batch) == (algo, iterations, envs, 256)
    assert ft.critic_warmup <= iterations // 4 and ft.eval_every == 0
    if algo == "qc":  # qc's replay holds the quickstart's own demonstrations
        assert ft.demos == str(tmp_path / "demos.zarr")


def test_an_aloha_quickstart_runs_every_stage_and_reports_its_stages(tmp_path, capsys):
    out = tmp_path / "qs"
    assert hgar(["quickstart", "--task", "aloha-mouse", "--budget", "smoke", "--out", str(out)]) == 0
    report = (out / "report.md").read_text()
    assert "# hgar quickstart: HGAR-AlohaMouse-v0, budget `smoke`" in report
    assert "| policy | success rate (95% CI) | score | mean length | mouse_on_pad |" in report  # the stage table
    assert "| fine-tuned (qc) |" in report  # the mouse's method
    assert "(eval_pretrained/videos/seed_100000.gif)" in report
    assert not (out / "eval_pretrained" / "prediction.png").exists()  # a state policy: no picture, and says so
    assert "No prediction picture" in (out / "eval_pretrained" / "summary.md").read_text()
    assert QuickstartArgs(task="aloha-mouse").out == "runs/quickstart/aloha-mouse"
