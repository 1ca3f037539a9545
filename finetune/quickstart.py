"""``hgar quickstart``: the whole pipeline on a small default, into one run directory.

    hgar quickstart                      # PushT, about 24 minutes on a 2-core CPU
    hgar quickstart --task pusht-m --budget smoke

Stages, each skipped when its output is already there (so an interrupted quickstart resumes):
collect expert demonstrations -> pretrain H-GAR (tiny preset, low-dim) -> evaluate closed loop -> fine-tune
the refiner with RL (DPPO) -> evaluate again -> write ``report.md`` (metrics table, learning curves, a video,
the goal/intermediate prediction picture). It lives in ``finetune`` because it sits on top of all three
packages.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path
from typing import NamedTuple


class Budget(NamedTuple):
    """What each stage does. It counts steps, never minutes, so that a quickstart's figures do not depend
    on the machine it ran on."""
    demos: int
    pretrain_steps: int
    ft_iterations: int
    ft_chunks: int  # chunks per fine-tuning iteration
    ft_envs: int  # envs that collect them
    eval_episodes: int
    eval_max_steps: int | None  # None: the env's own limit


BUDGETS = {
    "default": Budget(200, 3000, 20, 256, 4, 50, None),
    "smoke": Budget(3, 4, 1, 8, 2, 2, 24),  # a check that every stage runs, in about a minute; its figures mean nothing
}
# Rates measured on the 2-core CPU by the default quickstart (24.6 min in all): expert PushT episodes
# 0.27 s each, tiny low-dim pretraining 0.29 s per step (3,000 in 14.7 min), 50 evaluation episodes 90 s
# with 2 envs (a weak policy's episodes run to the time limit), about 20 s of set-up for the fine-tuning
# stage (its envs load the checkpoint), then 16 s per DPPO iteration of 256 chunks (20 in 346 s).
SEC_PER_DEMO, SEC_PER_STEP, SEC_PER_EVAL_EPISODE, FINETUNE_SETUP_S, SEC_PER_FT_CHUNK = 0.27, 0.29, 90 / 50, 20, 16 / 256


def expected_minutes(budget: str) -> float:
    b = BUDGETS[budget]
    short = 1.0 if b.eval_max_steps is None else b.eval_max_steps / 300  # evaluation time scales with episode length
    seconds = (b.demos * SEC_PER_DEMO + b.pretrain_steps * SEC_PER_STEP
               + 2 * b.eval_episodes * SEC_PER_EVAL_EPISODE * short
               + FINETUNE_SETUP_S + b.ft_iterations * b.ft_chunks * SEC_PER_FT_CHUNK)
    return seconds / 60


def _plot_pretrain(log_csv: Path, out_png: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(log_csv, newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["train/loss"]]
    fig, ax = plt.subplots(figsize=(5.5, 3.2))
    ax.plot([int(r["step"]) for r in rows], [float(r["train/loss"]) for r in rows], lw=1)
    ax.set_xlabel("pretraining step")
    ax.set_ylabel("train/loss (sum of the four)")
    ax.set_yscale("log")
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png


def run(task: str = "pusht", budget: str = "default", out: str | Path = "runs/quickstart") -> Path:
    import json

    import hgar_env
    from finetune.train import FinetuneArgs, train as finetune
    from hgar_env.collect import collect
    from hgar_policy.evaluate import evaluate
    from hgar_policy.report import summary_line
    from hgar_policy.train import TrainArgs, train as pretrain

    if budget not in BUDGETS:
        raise ValueError(f"unknown budget {budget!r}; valid: {', '.join(BUDGETS)}")
    env_id = hgar_env.env_id(task)
    b = BUDGETS[budget]
    out = Path(out) / task
    out.mkdir(parents=True, exist_ok=True)
    minutes = expected_minutes(budget)
    expect = f"about {minutes:.0f} min" if minutes >= 1 else "under a minute"
    print(f"hgar quickstart: {env_id}, budget {budget!r}: {expect} on a 2-core CPU "
          f"(more on PushT-M, whose episodes are longer); results in {out}", flush=True)
    start = time.perf_counter()

    def stage(k: int, name: str, done: bool) -> bool:
        state = "already there, reused" if done else "running"
        print(f"[{k}/6] {name}: {state} ({(time.perf_counter() - start) / 60:.1f} min so far)", flush=True)
        return not done

    data = out / "demos.zarr"
    if stage(1, f"collect {b.demos} expert demonstrations", data.exists()):
        collect(task, b.demos, data)
    pre = out / "pretrain"
    if stage(2, f"pretrain H-GAR (tiny, low-dim, {b.pretrain_steps} steps)",
             (pre / "checkpoint" / "config.json").exists()):
        # float32 (amp off): the README's quickstart figures were measured so, and a step budget reproduces them
        pretrain(TrainArgs(task=task, data=str(data), out=str(pre), obs_mode="lowdim", steps=b.pretrain_steps,
                           val_every=max(1, b.pretrain_steps // 4), amp=False))
    ev_kw = dict(episodes=b.eval_episodes, num_envs=2, videos=1, max_episode_steps=b.eval_max_steps)

    def evaluated(run_dir: Path, checkpoint: Path, k: int, name: str) -> dict:
        if stage(k, name, (run_dir / "results.json").exists()):
            evaluate(checkpoint, task, out=run_dir, **ev_kw)
        return json.loads((run_dir / "results.json").read_text())

    before = evaluated(out / "eval_pretrained", pre / "checkpoint", 3,
                       f"evaluate the pretrained policy ({b.eval_episodes} seeds)")
    ft = out / "finetune"
    if stage(4, f"fine-tune the refiner with DPPO ({b.ft_iterations} iterations of {b.ft_chunks} chunks)",
             (ft / "checkpoint" / "finetune_state.pt").exists() and (ft / "done").exists()):
        finetune(FinetuneArgs(checkpoint=str(pre / "checkpoint"), task=task, out=str(ft), iterations=b.ft_iterations,
                              frames_per_batch=b.ft_chunks, num_envs=b.ft_envs, eval_every=0,
                              max_episode_steps=b.eval_max_steps,
                              resume=(ft / "checkpoint" / "finetune_state.pt").exists(), actor_lr=1e-5, eta=0.0,
                              min_std=0.05, amp=False))
        (ft / "done").write_text("")
    after = evaluated(out / "eval_finetuned", ft / "checkpoint", 5,
                      f"evaluate the fine-tuned policy ({b.eval_episodes} seeds)")
    stage(6, "write the report", False)
    report = _report(out, env_id, before, after, summary_line)
    print(f"hgar quickstart: done in {(time.perf_counter() - start) / 60:.1f} min; open {report}")
    return report


def _report(out: Path, env_id: str, before: dict, after: dict, summary_line) -> Path:
    from finetune.train import plot_curve

    curves = [_plot_pretrain(out / "pretrain" / "log.csv", out / "pretrain_loss.png")]
    if (out / "finetune" / "log.csv").exists():
        curves.append(plot_curve(out / "finetune" / "log.csv", out / "finetune_curve.png"))
    lines = [f"# hgar quickstart: {env_id}", "",
             "| policy | success rate (95% CI) | score | mean length |", "|---|---|---|---|"]
    for name, r in (("pretrained (imitation)", before), ("fine-tuned (DPPO)", after)):
        m = r["metrics"]
        lo, hi = m["success_ci95"]
        score = f"{m['score']:.3f}" if "score" in m else "-"
        lines.append(f"| {name} | {m['success_rate']:.1%} ({lo:.1%}-{hi:.1%}) | {score} | {m['mean_length']:.1f} |")
    lines += ["", f"- before: {summary_line(before)}", f"- after: {summary_line(after)}", "",
              "## Learning curves", ""] + [f"![{c.stem}]({c.name})" for c in curves]
    for label, run in (("pretrained", "eval_pretrained"), ("fine-tuned", "eval_finetuned")):
        for video in (out / run).glob("videos/*.gif"):
            lines += ["", f"## A {label} episode", "", f"![{video.name}]({run}/videos/{video.name})"]
            break
    if (out / "eval_pretrained" / "prediction.png").exists():
        lines += ["", "## Goal and intermediate prediction (pretrained policy)", "",
                  "![prediction](eval_pretrained/prediction.png)"]
    report = out / "report.md"
    tmp = report.with_suffix(".md.tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(report)
    return report


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="hgar quickstart", description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="pusht")
    p.add_argument("--budget", default="default", choices=list(BUDGETS))
    p.add_argument("--out", default="runs/quickstart")
    args = p.parse_args(argv)
    try:
        run(args.task, args.budget, args.out)
    except ValueError as err:
        print(f"hgar quickstart: {err}", file=sys.stderr)
        return 2
    return 0
