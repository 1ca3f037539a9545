"""What the pipelines of the application layer (``hgar quickstart``, ``hgar study``) share: a run
directory whose JSON file records the settings and the stages done, the loop that runs the stages not
yet done (reusing the others, and saying where Ctrl-C stopped), and the stages themselves (collect,
train or fine-tune with resume, evaluate).
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Callable, NamedTuple

from hgar_env.errors import UserError


class RunState:
    """``<out>/<file>``: a pipeline's settings and its stages done, rewritten atomically. A directory that
    holds this kind of run with other settings is refused (``overwrite`` starts it again); one that holds
    anything else is never removed."""

    def __init__(self, out: Path, want: dict, overwrite: bool, file: str, kind: str):
        self.file, self.kind = out / file, kind
        if out.exists() and any(out.iterdir()):
            saved = json.loads(self.file.read_text()) if self.file.exists() else None
            if saved is None:  # not ours: never removed, even with --overwrite
                raise UserError(f"{out} is not empty and holds no {kind}; give another --out")
            if overwrite:
                shutil.rmtree(out)
            elif saved["settings"] != want:
                raise UserError(self._refusal(out, saved["settings"], want))
        out.mkdir(parents=True, exist_ok=True)
        self.done: dict = json.loads(self.file.read_text())["done"] if self.file.exists() else {}
        self.settings = want
        self._write()

    def _refusal(self, out: Path, old: dict, want: dict) -> str:
        diff = ", ".join(f"{k} {old.get(k)!r} -> {v!r}" for k, v in want.items() if old.get(k) != v)
        return (f"{out} holds a {self.kind} with other settings ({diff}); give another --out, or --overwrite "
                "to start it again")

    def mark(self, stage: str, seconds: float) -> None:
        self.done[stage] = {"minutes": round(seconds / 60, 2)}
        self._write()

    def _write(self) -> None:
        write_text(self.file, json.dumps({"settings": self.settings, "done": self.done}, indent=1))


def write_text(path: Path, text: str) -> Path:
    """``text`` into ``path`` through a temporary file and a rename: never half-written."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)
    return path


SKIPPED = object()  # what a stage's ``do`` returns when it chose not to run: not marked done, asked again next time


class Stage(NamedTuple):
    """One stage of a pipeline: ``do`` makes ``result`` (a path; None: nothing to check). A stage done
    before is reused while its result is still there, or while every stage in ``feeds`` (the later
    stages that read it) is reused: a run directory moved to a new machine without its large files
    (demonstrations, checkpoints) keeps its finished results and re-makes only what a stage still to
    run reads."""

    name: str
    text: str
    do: Callable[[], object]
    result: Path | None = None
    feeds: tuple[str, ...] = ()


def reused_stages(done: dict, work: list[Stage], always: tuple[str, ...] = ()) -> set[str]:
    """The names of the stages of ``work`` that ``run_stages`` reuses."""
    by_name = {s.name: s for s in work}
    memo: dict[str, bool] = {}

    def reused(name: str) -> bool:
        if name not in memo:
            s = by_name[name]
            memo[name] = name in done and name not in always and (
                s.result is None or s.result.exists() or (bool(s.feeds) and all(reused(f) for f in s.feeds)))
        return memo[name]

    return {s.name for s in work if reused(s.name)}


def run_stages(state: RunState, work: list[Stage], always: tuple[str, ...] = ()) -> float:
    """Run each stage of ``work`` in order, skipping those done before (``reused_stages``; never those
    in ``always``), each announced in one line; returns the minutes taken. A stage whose ``do`` returns
    ``SKIPPED`` is not marked done. Ctrl-C raises KeyboardInterrupt naming the stage and what it kept."""
    start = time.perf_counter()
    reused = reused_stages(state.done, work, always)
    for k, (name, text, do, *_) in enumerate(work, 1):
        so_far = (time.perf_counter() - start) / 60
        if name in reused:
            how = "done before, reused"
        elif name in state.done and name not in always:
            how = "running, its result gone: again"
        else:
            how = "running"
        print(f"[{k}/{len(work)}] {text}: {how} ({so_far:.1f} min so far)", flush=True)
        if name in reused:
            continue
        began = time.perf_counter()
        try:
            outcome = do()
        except KeyboardInterrupt as stop:
            kept = str(stop) or "nothing of this stage was kept"
            raise KeyboardInterrupt(f"stage {k}/{len(work)} ({name}): {kept}; run the same command again to "
                                    "resume") from None
        took = time.perf_counter() - began
        if outcome is SKIPPED:
            print(f"[{k}/{len(work)}] {name}: skipped", flush=True)
            continue
        state.mark(name, took)
        print(f"[{k}/{len(work)}] {name}: done in {took / 60:.1f} min", flush=True)
    return (time.perf_counter() - start) / 60


def collect_stage(task: str, episodes: int, data: Path) -> None:
    """The expert's demonstrations into ``data``; a complete dataset there is reused if it is the one asked for."""
    from hgar_env.data import dataset
    from hgar_env.data.collect import collect

    if data.exists():  # complete, but the run stopped before marking it: reuse it if it is the one asked for
        demos = dataset.load(data)
        if demos.n_episodes == episodes and demos.attrs.get("task") == task:
            return
        raise UserError(f"{data} holds another dataset ({demos.n_episodes} episodes of {demos.attrs.get('task')})")
    collect(task, episodes, data)


def train_stage(args) -> None:
    """A training stage (pretrain or fine-tune): resumed from its checkpoint when it was interrupted,
    started afresh when it was stopped before its first checkpoint."""
    from dataclasses import replace

    from finetune.train import STATE as FT_STATE, FinetuneArgs, train as finetune
    from hgar_policy.train import STATE as PRE_STATE, train as pretrain

    fine = isinstance(args, FinetuneArgs)
    state = FT_STATE if fine else PRE_STATE
    resume = (Path(args.out) / "checkpoint" / state).exists()
    (finetune if fine else pretrain)(replace(args, resume=resume, overwrite=not resume))


def evaluate_stage(policy, task: str, out: Path, ev_kw: dict) -> None:
    """``hgar eval`` of ``policy`` (a checkpoint, "expert", "random" or "lerobot:DIR") into the run directory ``out``."""
    from hgar_policy.evaluation.evaluate import evaluate

    named = policy in ("expert", "random") or str(policy).startswith("lerobot:")
    flags = {"episodes": "--episodes", "seed_start": "--seed-start", "num_envs": "--num-envs", "videos": "--videos",
             "max_episode_steps": "--max-steps"}
    command = " ".join(["hgar eval --policy", str(policy), "--task", task, "--out", str(out),
                        *(f"{flags[k]} {v}" for k, v in ev_kw.items() if k in flags and v is not None)])
    evaluate(policy if named else Path(policy), task, out=out, command=command, **ev_kw)
