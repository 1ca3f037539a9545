"""LeRobot's own training script (``lerobot-train``) as a stage of ``hgar study``: one run to its end
(``lerobot_train``), or a run stopped at each point of a learning curve and resumed for the next
(``lerobot_train_to``, ``hgar study table1 --lerobot-steps N --curve ...``).

Both run in LeRobot's venv (docs/datasets.md, LeRobot) and resume with LeRobot's own ``--resume`` from
its last save: its step, optimiser, schedule and random state (the batches drawn after a resume are not
an uninterrupted run's). The learning-rate schedule is always the one that ends at the run's ``steps``.
"""

from __future__ import annotations

import json
import math
import shutil
import tempfile
import time
from pathlib import Path

from hgar_env.errors import UserError

# a curve in minutes stops LeRobot's run at its first save after each point's time: a save every 200
# steps (about 40 s of its 64-128-256 Diffusion Policy here) bounds what a point overshoots its minutes
CURVE_SAVE_EVERY = 200
SECONDS = "seconds.json"  # in the run's output directory: the training seconds at each save, across resumes


def _command(data: Path, out: Path, steps: int, options: tuple[str, ...], log_freq: int, save_every: int,
             workers: int) -> list[str]:
    import sys

    import torch

    from hgar_env.data.lerobot_format import lerobot_dataset_class

    lerobot_dataset_class()  # a missing LeRobot is said before anything runs
    train = shutil.which("lerobot-train", path=str(Path(sys.executable).parent)) or shutil.which("lerobot-train")
    saved = out / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    if saved.exists():
        return [train, f"--config_path={saved}", "--resume=true"]
    shutil.rmtree(out, ignore_errors=True)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    return [train, f"--dataset.repo_id=local/{data.name}", f"--dataset.root={data}", "--policy.type=diffusion",
            f"--policy.device={device}", "--policy.push_to_hub=false", f"--steps={steps}", f"--save_freq={save_every}",
            "--eval_freq=0", f"--num_workers={workers}", "--wandb.enable=false", "--seed=0", f"--log_freq={log_freq}",
            *options, f"--output_dir={out}"]


def _env() -> dict:
    import os

    return {**os.environ, "HF_HUB_OFFLINE": "1"}


def saved_step(out: Path) -> int:
    """The step of the run's last save (0: none yet)."""
    state = out / "checkpoints" / "last" / "training_state" / "training_step.json"
    try:
        return int(json.loads(state.read_text())["step"])
    except (FileNotFoundError, json.JSONDecodeError, KeyError):  # none yet, or mid-save
        return 0


def saves(out: Path) -> dict[int, Path]:
    """The run's complete saves, step -> directory: LeRobot saves one after another and points ``last`` at
    each once it is written, so every save up to ``last``'s is complete."""
    last = saved_step(out)
    found = {}
    for d in (out / "checkpoints").glob("[0-9]*") if last else ():
        if d.is_dir() and d.name.isdigit() and int(d.name) <= last:
            found[int(d.name)] = d
    return dict(sorted(found.items()))


def _prune(out: Path, keep: tuple[int, ...] = ()) -> None:
    """Every checkpoint but the last and those of the steps in ``keep``."""
    last = (out / "checkpoints" / "last").resolve()
    for old in (out / "checkpoints").iterdir():
        if old.is_dir() and not old.is_symlink() and old.resolve() != last and not (
                old.name.isdigit() and int(old.name) in keep):
            shutil.rmtree(old)


def lerobot_train(data: Path, out: Path, steps: int, options: tuple[str, ...], log: Path, log_freq: int = 200,
                  save_every: int | None = None, workers: int = 0) -> None:
    """``lerobot-train`` for ``steps`` steps of its Diffusion Policy on the LeRobotDataset in ``data``, into
    ``out`` (its output directory), with ``options`` for the policy's size and ``workers`` data-loading
    processes; its output goes to ``log``. Used by the study's stage and ``benchmarks/train_rate.py``.

    Without ``save_every``, ``out`` is removed first and the run saves once, at its end. With it, the run
    saves every ``save_every`` steps, and one interrupted after a save resumes from its last; once it is
    done, only the last checkpoint is kept."""
    import subprocess

    if not save_every:
        shutil.rmtree(out, ignore_errors=True)
    cmd = _command(data, out, steps, options, log_freq, save_every or steps, workers)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a" if "--resume=true" in cmd else "w") as f:
        done = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=_env())
    if done.returncode != 0:
        raise UserError(f"lerobot-train failed (exit {done.returncode}); its output is in {log}")
    _prune(out)


def lerobot_train_to(data: Path, out: Path, steps: int, options: tuple[str, ...], log: Path, *,
                     seconds: float | None = None, step: int | None = None, save_every: int = CURVE_SAVE_EVERY,
                     workers: int = 0, poll: float = 0.5) -> tuple[float, Path]:
    """Train (or resume) LeRobot's run in ``out``, whose schedule ends at ``steps``, until its first save at
    or after ``seconds`` of its own training (every resume's set-up counted, as ``hgar pretrain
    --minutes`` counts) or at ``step`` (a multiple of ``save_every``); then stop it. Returns that save,
    the curve's point: its training seconds and its directory (kept until the next point's call). The
    seconds at each save are kept in ``out`` (``SECONDS``), so that a study interrupted between two saves
    resumes from the last one's clock. A run that saves faster than it is watched (a few steps a second)
    may go on past its point before it stops: the point is still its own save, and the next resumes from
    the last."""
    import subprocess

    if (seconds is None) == (step is None):
        raise ValueError("give the point as seconds or as a step, one of them")
    clock_file = out / SECONDS
    clock = {int(k): v for k, v in json.loads(clock_file.read_text()).items()} if clock_file.exists() else {}

    def point() -> int | None:
        """The first save that reaches the point, among those with a clock."""
        for at in saves(out):
            if at in clock and (at >= steps or (at >= step if step is not None else clock[at] >= seconds)):
                return at
        return None

    found = point()
    if found is None:
        at = saved_step(out)
        so_far = float(clock.get(at, 0.0))
        cmd = _command(data, out, steps, options, max(1, min(100, save_every // 2)), save_every, workers)
        out.parent.mkdir(parents=True, exist_ok=True)
        began = time.perf_counter()

        def look() -> int | None:
            """The clock of the saves made since the last look; the point, once one reaches it."""
            nonlocal at
            new = [s for s in saves(out) if s > at]
            if new:
                at, spent = new[-1], round(so_far + time.perf_counter() - began, 1)
                clock.update({s: spent for s in new})
                _write_json(clock_file, {str(k): v for k, v in clock.items()})
            return point()

        with open(log, "a" if "--resume=true" in cmd else "w") as f:
            proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=_env())
            try:
                while found is None:
                    ended = proc.poll() is not None
                    found = look()
                    if ended:
                        break
                    time.sleep(poll)
            finally:
                if proc.poll() is None:  # at its point, or interrupted (Ctrl-C): its saves are kept
                    proc.terminate()
                    proc.wait()
                look()  # a save made while it stopped gets its clock too, so that the next point resumes from it
        if found is None and proc.returncode != 0:
            raise UserError(f"lerobot-train failed (exit {proc.returncode}); its output is in {log}")
        if found is None:
            raise UserError(f"lerobot-train ended at step {at} before its point; its output is in {log}")
    _prune(out, keep=(found,))
    return clock[found], saves(out)[found]


def curve_save_every(points: list[int], steps: int) -> int:
    """The save interval of a curve in steps: one that lands on every point and on the schedule's end."""
    return math.gcd(*points, steps)


def snapshot(save: Path, to: Path) -> None:
    """A save's ``pretrained_model`` (what ``hgar eval --policy lerobot:DIR`` reads) copied to ``to``."""
    from hgar_policy.runs import replace_dir

    to.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".curve.tmp-", dir=to.parent))
    shutil.copytree(save / "pretrained_model", tmp / "pretrained_model")
    replace_dir(tmp / "pretrained_model", to)
    shutil.rmtree(tmp)


def _write_json(path: Path, value) -> None:
    from hgar_app.stages import write_text

    write_text(path, json.dumps(value, indent=1))
