"""The ``hgar`` command: every option of every subcommand explained; mistakes end in one line and exit 2;
Ctrl-C ends in one line saying what was kept, and what it kept resumes."""

import dataclasses
import importlib
import os
import re
import signal
import subprocess
import sys
import time
import typing

import pytest

from hgar_app import cli
from hgar_app.cli import COMMANDS, main as hgar


@pytest.mark.parametrize("name", list(COMMANDS))
def test_every_option_of_every_subcommand_has_a_help_text_with_its_default_and_choices(name, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "10000")  # argparse wraps at hyphens ("aloha-/towel") on narrow terminals
    module, cls_name, *_ = COMMANDS[name]
    cls = getattr(importlib.import_module(module), cls_name)
    assert hgar([name, "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        doc = " ".join(cli.field_docs(cls)[f.name].split())
        assert doc and doc in text, f"hgar {name}: {f.name} has no help text"
        if f.metadata.get("positional"):
            continue
        flag = "--" + f.name.replace("_", "-")
        assert flag in text
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        after = text[text.index(doc) + len(doc):][:80]
        says_default = f.default is None and "default" in doc  # e.g. "(default: runs/pretrain/<task>-<obs-mode>)"
        assert after.startswith(" (required)" if required else " (default") or says_default, f"{flag}: {after!r}"
        kind = hints[f.name]
        if typing.get_origin(kind) is typing.Literal:
            assert "{" + ",".join(typing.get_args(kind)) + "}" in text


def test_a_percent_sign_in_a_help_text_is_shown_as_it_is(capsys):
    @dataclasses.dataclass
    class Args:
        share: float = 0.5
        """the share kept, 50 % by default"""

    with pytest.raises(SystemExit):
        cli.build_parser(Args, "hgar demo").parse_args(["--help"])
    assert "the share kept, 50 % by default (default: 0.5)" in " ".join(capsys.readouterr().out.split())


def test_required_inputs_are_required(capsys):
    assert hgar(["finetune"]) == 2
    assert "the following arguments are required: --checkpoint" in capsys.readouterr().err
    assert hgar(["pretrain"]) == 2
    assert "the following arguments are required: --data" in capsys.readouterr().err


@pytest.mark.parametrize("argv, says", [
    (["pretrain", "--data", "/etc/passwd"], "/etc/passwd: not a zarr dataset"),
    (["pretrain", "--data", "x.zarr", "--task", "pusht", "--steps", "-1"], "--steps must be at least 1, got -1"),
    (["pretrain", "--data", "x.zarr", "--preset", "huge"], "invalid choice: 'huge' (choose from 'tiny', 'small', 'paper')"),
    (["pretrain", "--data", "x.zarr", "--task", "pushy"], "unknown task 'pushy'; valid: pusht, pusht-m"),
    (["pretrain", "--data", "missing.zarr"], "missing.zarr: no such dataset"),
    (["finetune", "--checkpoint", "x", "--reward", "sucess"], "invalid choice: 'sucess' (choose from 'success', 'dense', 'progress', 'shaped')"),
    (["finetune", "--checkpoint", "nowhere"], "no H-GAR checkpoint at nowhere"),
    (["finetune", "--checkpoint", "x", "--gamma", "2"], "--gamma must be in (0, 1], got 2.0"),
    (["collect", "--episodes", "0"], "--episodes must be at least 1, got 0"),
    (["collect", "--task", "pusht", "--randomize", "--episodes", "1", "--out", "{tmp}/r.zarr"], "has no randomisation option"),
    (["eval", "--policy", "random"], "give the task (--task)"),
    (["eval", "--policy", "expert", "--task", "pusht", "--episodes", "0"], "--episodes must be at least 1, got 0"),
    (["compare", "{tmp}/nothing"], "no results.json"),
    (["quickstart", "--budget", "huge"], "invalid choice: 'huge' (choose from 'default', 'smoke')"),
])
def test_mistakes_end_in_one_line_and_exit_2(argv, says, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert hgar([a.format(tmp=tmp_path) for a in argv]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in captured.err, captured.err
    assert err.startswith(f"hgar {argv[0]}: ") and says in err, err


def test_the_installed_command_reports_a_bad_dataset_without_a_traceback(tmp_path):
    done = subprocess.run([sys.executable, "-m", "hgar_app.cli", "pretrain", "--data", "/etc/passwd"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert done.stderr.strip().splitlines() == [done.stderr.strip()]


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])  # Ctrl-C, and a job scheduler's notice
def test_ctrl_c_saves_a_resumable_run_and_says_so_in_one_line(tmp_path, sig):
    from hgar_env.data.collect import collect

    data = collect("pusht", 2, tmp_path / "d.zarr", progress=False)
    assert data["episodes_played"] == 2
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "hgar_app.cli", "pretrain", "--data", str(tmp_path / "d.zarr"), "--out", str(out),
           "--steps", "100000", "--batch-size", "4", "--val-every", "100000", "--no-progress"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
    deadline = time.time() + 120
    log = out / "log.csv"
    # the loop has begun (a step's row is logged, so the Ctrl-C handler is in place), however slow the machine
    while not (log.exists() and len(log.read_text().splitlines()) > 1) and time.time() < deadline:
        time.sleep(0.2)
    proc.send_signal(getattr(signal, sig))
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "Traceback" not in err, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("hgar pretrain: interrupted; saved a resumable checkpoint at step ")
    assert last.endswith(f"in {out / 'checkpoint'}; continue with the same command and --resume")
    import torch

    step = int(torch.load(out / "checkpoint" / "train_state.pt", weights_only=True)["step"])
    assert step >= 1
    resumed = subprocess.run(cmd[:-5] + ["--steps", str(step + 2), "--batch-size", "4", "--val-every", "100000",
                                         "--no-progress", "--resume"], capture_output=True, text=True, env=env, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert f"{step + 2} steps" in resumed.stdout and "next: hgar eval --policy" in resumed.stdout



def test_sigterm_stops_any_command_as_ctrl_c_does_and_the_old_handler_comes_back():
    from hgar_app.cli import _sigterm_as_ctrl_c

    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt):  # what fine-tuning and collection catch to say what they kept
        with _sigterm_as_ctrl_c():
            signal.raise_signal(signal.SIGTERM)
    assert signal.getsignal(signal.SIGTERM) is before


@pytest.mark.parametrize("name", list(COMMANDS))
def test_help_texts_are_one_line_and_the_common_options_come_before_the_advanced(name, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "10000")
    module, cls_name, *_ = COMMANDS[name]
    cls = getattr(importlib.import_module(module), cls_name)
    for field, doc in cli.field_docs(cls).items():
        assert len(doc) <= 160, f"hgar {name} --{field}: a help text of {len(doc)} characters"
    assert hgar([name, "--help"]) == 0
    text = capsys.readouterr().out
    common = getattr(cls, "COMMON", None)
    if common is None:
        assert "advanced options" not in text
        return
    head, advanced = text.split("advanced options:")
    for f in dataclasses.fields(cls):
        if f.metadata.get("positional"):
            continue
        flag = re.compile(r"\n  --" + f.name.replace("_", "-") + r"[ ,\n]")  # "  --steps N", "  --resume, --no-resume"
        assert flag.search(head if f.name in common else advanced), f"hgar {name}: --{f.name} in the wrong group"


@pytest.mark.parametrize("argv", [["finetune", "--checkpoint", "c", "--clip-base", "0.001"],
                                  ["finetune", "--checkpoint", "c", "--reward-scale"],
                                  ["pretrain", "--data", "d", "--shift", "1"]])
def test_options_measured_to_give_nothing_are_gone(argv, capsys):
    assert hgar(argv) == 2
    assert "unrecognized arguments" in capsys.readouterr().err


def test_a_bug_inside_a_command_keeps_its_traceback_instead_of_posing_as_a_bad_input(monkeypatch):
    import hgar_policy.evaluation.evaluate as evaluate_module

    def broken(*args, **kwargs):
        import numpy as np

        return np.zeros(3) + np.zeros(4)  # a library bug: numpy's ValueError, not a UserError

    monkeypatch.setattr(evaluate_module, "evaluate", broken)
    with pytest.raises(ValueError, match="could not be broadcast"):
        hgar(["eval", "--policy", "random", "--task", "pusht", "--no-progress"])
