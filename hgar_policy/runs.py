"""Run directories of the trainers (``hgar pretrain``, ``hgar finetune``): nothing saved is lost.

- ``start_run``: a directory that already holds a run is continued (``resume``, with the same settings)
  or replaced (``overwrite``), never silently restarted over it.
- ``open_log``: a CSV log with exactly one header; on resume, the rows logged after the checkpoint being
  resumed are dropped, so the log reads as one uninterrupted run; ``logged_seconds`` is the wall time its
  kept rows reached, where a resumed run's clock goes on.
- ``StopAtStepEnd``: Ctrl-C (or SIGTERM, a scheduler's notice before it kills a job) is taken at the end
  of the current step, so the state saved on the way out is a consistent, resumable one; a second one
  stops at once.
- ``replace_dir``: a directory (a checkpoint, a report) put into place in one rename.
- ``run_name``: a checkpoint's run, as a name for the directories made from it.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import sys
from pathlib import Path

from hgar_env.errors import UserError

RUN_FILES = ("run.json", "log.csv", "checkpoint", "best")  # any of them: the directory holds a run


def start_run(out: Path, args: dict, state_file: str, resume: bool, overwrite: bool, ignore: set[str],
              removed: dict | None = None) -> None:
    """Check that ``out`` may take this run, before any work; raise UserError naming the way out.

    ``args``: this run's settings (saved in ``run.json``); on resume, those not in ``ignore`` (budgets,
    progress bars) must equal the saved ones. ``removed``: options no longer offered, each with the value
    that turned it off; a run saved with one on cannot be resumed as it ran. ``overwrite`` removes the old
    run.
    """
    if resume and overwrite:
        raise UserError("--resume and --overwrite exclude each other")
    holds_run = any((out / name).exists() for name in RUN_FILES)
    if resume:
        if not (out / "checkpoint" / state_file).exists():
            raise UserError(f"nothing to resume in {out} (no {out / 'checkpoint' / state_file}); "
                            "run without --resume to start it")
        saved = json.loads((out / "run.json").read_text()).get("args", {}) if (out / "run.json").exists() else {}
        changed = {k: (saved[k], v) for k, v in args.items()
                   if k in saved and k not in ignore and not _same_setting(saved[k], v)}
        gone = {k: saved[k] for k, off in (removed or {}).items() if k in saved and saved[k] != off}
        if gone:
            raise UserError(f"{out} was started with options this version no longer has "
                            f"({', '.join(f'{k}={v!r}' for k, v in gone.items())}); start a new run elsewhere")
        if changed:
            diff = ", ".join(f"{k} {a!r} -> {b!r}" for k, (a, b) in changed.items())
            raise UserError(f"{out} was started with other settings ({diff}); resume with the run's own, "
                            "or start a new run elsewhere")
    elif holds_run:
        if not overwrite:
            raise UserError(f"{out} already holds a run; pass --resume to continue it or --overwrite to replace it")
        for name in RUN_FILES + ("tb", "evals", "curve.png", "replay"):
            path = out / name
            if path.is_dir():
                shutil.rmtree(path)
            elif path.exists():
                path.unlink()


def _same_setting(saved, value) -> bool:
    """Whether a saved setting and this run's are the same: equal, or two spellings of one existing path
    (a run started with ``--data runs/x.zarr`` resumes with ``--data /abs/runs/x.zarr``)."""
    if saved == value:
        return True
    return (isinstance(saved, str) and isinstance(value, str) and os.path.exists(saved) and os.path.exists(value)
            and os.path.samefile(saved, value))


def open_log(path: Path, header: list[str], resume_at: int | None):
    """A CSV log (file, writer) to append rows to. Without ``resume_at`` a new log; with it, the rows of
    an existing one whose first column is at most ``resume_at`` are kept (one header, whatever the file
    held before)."""
    rows = _rows_up_to(path, header[0], resume_at) if resume_at is not None else []
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        csv.writer(f).writerows([header, *rows])
    tmp.replace(path)
    f = path.open("a", newline="")
    return f, csv.writer(f)


def logged_seconds(path: Path, resume_at: int, column: str = "time/elapsed_s") -> float:
    """The ``column`` of the last row of the CSV log at ``path`` whose first column is at most
    ``resume_at`` (the seconds a resumed run had already spent); 0 without such a row."""
    if not path.exists():
        return 0.0
    with open(path, newline="") as f:
        header = next(csv.reader(f), [])
    rows = _rows_up_to(path, header[0], resume_at) if column in header else []
    value = rows[-1][header.index(column)] if rows else ""
    return float(value) if value else 0.0


def _rows_up_to(path: Path, first_column: str, resume_at: int) -> list[list[str]]:
    """The data rows of the CSV log at ``path`` (any header row skipped) whose first column is at most
    ``resume_at``; none if there is no log."""
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return [r for r in csv.reader(f) if r and r[0] != first_column and int(float(r[0])) <= resume_at]


class StopAtStepEnd:
    """``with StopAtStepEnd() as stop:`` ... ``if stop.requested: save and raise``: the first Ctrl-C or
    SIGTERM only asks the loop to stop after its current step; a second one raises KeyboardInterrupt at
    once. Outside the main thread (where signals cannot be caught) both behave as they did before."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, note: str = ""):
        self.requested = False
        self.note = note
        self._previous: dict = {}

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        name = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name
        print(f"\n{name}: stopping after this step{self.note} (Ctrl-C again to stop at once)", file=sys.stderr,
              flush=True)

    def __enter__(self):
        try:
            self._previous = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
        except ValueError:  # not the main thread
            self._previous = {}
        return self

    def __exit__(self, *exc):
        for s, previous in self._previous.items():
            signal.signal(s, previous)
        return False


def replace_dir(new: Path, target: Path) -> None:
    """Put the complete directory ``new`` at ``target``; an old ``target`` is moved aside first and
    removed last, so a complete one always exists. Files get the usual permissions (umask), whatever
    the writer (``mkdtemp``, safetensors) gave them."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(new, 0o777 & ~umask)  # mkdtemp made it private
    for path in Path(new).rglob("*"):
        os.chmod(path, (0o777 if path.is_dir() else 0o666) & ~umask)
    if target.exists():
        old = target.with_name(f".{target.name}.old")
        shutil.rmtree(old, ignore_errors=True)
        target.rename(old)
        new.rename(target)
        shutil.rmtree(old, ignore_errors=True)
    else:
        new.rename(target)


def run_name(checkpoint: str | os.PathLike) -> str:
    """The run a checkpoint belongs to, as one name: ``runs/quickstart/pusht/pretrain/checkpoint`` ->
    ``quickstart-pusht-pretrain``; two checkpoints of different runs never share it (paths outside the
    working directory keep their last three parts)."""
    path = Path(checkpoint)
    if path.name == "checkpoint":
        path = path.parent
    try:
        parts = path.resolve().relative_to(Path.cwd().resolve()).parts
    except ValueError:
        parts = path.resolve().parts[-3:]
    if parts and parts[0] == "runs":
        parts = parts[1:]
    return "-".join(parts) or "checkpoint"
