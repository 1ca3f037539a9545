"""``hgar quickstart``: the whole pipeline on a small default, into one run directory.

    hgar quickstart                      # PushT, about 24 minutes on a 2-core CPU: runs/quickstart/pusht
    hgar quickstart --budget smoke       # every stage in under a minute: runs/quickstart/pusht-smoke
    hgar quickstart --task aloha-mouse   # any registered task; ALOHA's budget is its own (``hgar_app.budgets``)

Stages: collect expert demonstrations -> pretrain H-GAR (tiny preset, low-dim) -> evaluate closed loop ->
fine-tune with RL (the task's winning method: qc on PushT, the mouse and the drawer, DPPO elsewhere) ->
evaluate again -> write ``report.md`` (metrics table, learning curves, a video, the goal/intermediate
prediction picture).

The run directory's ``quickstart.json`` holds the run's settings (task, budget, every stage's
arguments) and the stages done. A stage is reused only when it is marked done under the same settings;
a stage that was interrupted resumes from its last checkpoint; a directory made with other settings is
refused (``--overwrite`` starts it again). The quickstart sits above the three packages, as the
application layer.
"""

from __future__ import annotations

import csv
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

from hgar_app.budgets import DEMO_SECONDS, RATES, REPLAY_SECONDS, budget_of, family
from hgar_app.stages import RunState, Stage, collect_stage, evaluate_stage, run_stages, train_stage, write_text

STATE_FILE = "quickstart.json"
# what the report and the stage lines call each fine-tuning method (hgar finetune --algo)
METHODS = {"dppo": "DPPO (the refiner's chain)", "qc": "qc (a chunk critic and residual over the frozen refiner)"}


@dataclass
class QuickstartArgs:
    """``hgar quickstart``'s options."""

    task: str = "pusht"
    """task name or env id: pusht, pusht-m, aloha-placement, aloha-drawer, aloha-mouse, aloha-towel"""
    budget: Literal["default", "smoke"] = "default"
    """default: the real run (PushT about 24 min); smoke: every stage on a tiny budget, a check of the install"""
    out: str | None = None
    """run directory (default: runs/quickstart/<task>, or runs/quickstart/<task>-<budget> for other budgets)"""
    overwrite: bool = False
    """start the quickstart in --out again from nothing (needed when it holds one with other settings)"""

    def __post_init__(self):
        import hgar_env

        hgar_env.env_id(self.task)  # UserError naming the valid tasks
        if self.out is None:
            name = self.task if self.budget == "default" else f"{self.task}-{self.budget}"
            self.out = f"runs/quickstart/{name}"


def expected_minutes(task: str, budget: str) -> float:
    """The quickstart's expected wall time on the 2-core CPU, from its family's measured ``RATES``."""
    import gymnasium as gym
    import hgar_env
    from finetune.recipes import recipe_for

    b, r = budget_of(task, budget), RATES[family(task)]
    algo = recipe_for(hgar_env.env_id(task)).settings["algo"]
    limit = gym.spec(hgar_env.env_id(task)).max_episode_steps
    # the rates were measured on 300-step tasks; an episode's time scales with the steps it may run
    length = (limit if b.eval_max_steps is None else min(limit, b.eval_max_steps)) / 300
    demo = DEMO_SECONDS.get(hgar_env.env_id(task), r.demo)
    seconds = (b.demos * demo + b.pretrain_steps * r.step + 2 * b.eval_episodes * r.eval_episode * length
               + r.finetune_setup + b.ft_iterations * b.ft_chunks * r.ft_chunk[algo]
               + (b.demos * REPLAY_SECONDS.get(hgar_env.env_id(task), 0.0) if algo == "qc" else 0.0))
    return seconds / 60


def stage_args(task: str, budget: str, out: Path):
    """The arguments of the pretraining and fine-tuning stages, and the evaluations' keywords."""
    import hgar_env
    from finetune.recipes import recipe_for
    from finetune.train import FinetuneArgs
    from hgar_policy.train import TrainArgs

    b = budget_of(task, budget)
    # float32 (amp off): the README's quickstart figures were measured so, and a step budget reproduces them
    pre = TrainArgs(task=task, data=str(out / "demos.zarr"), out=str(out / "pretrain"), obs_mode="lowdim",
                    steps=b.pretrain_steps, val_every=max(1, b.pretrain_steps // 4), amp=False)
    # the task's winning recipe (finetune.recipes.WINNER: qc on PushT, the drawer and the mouse, DPPO
    # elsewhere), sized to the budget: its iterations, chunks and envs, and no more critic-only iterations
    # than a quarter of them; qc learns from the quickstart's own demonstrations
    recipe = recipe_for(hgar_env.env_id(task)).settings
    sized = dict(minibatch=min(b.ft_chunks, recipe["minibatch"])) if recipe["algo"] == "dppo" else \
        dict(demos=str(out / "demos.zarr"))
    ft = FinetuneArgs(checkpoint=str(out / "pretrain" / "checkpoint"), task=task, out=str(out / "finetune"),
                      algo=recipe["algo"], iterations=b.ft_iterations, frames_per_batch=b.ft_chunks, num_envs=b.ft_envs,
                      eval_every=0, critic_warmup=min(recipe["critic_warmup"], b.ft_iterations // 4),
                      max_episode_steps=b.eval_max_steps, amp=False, **sized)
    ev = dict(episodes=b.eval_episodes, num_envs=2, videos=1, max_episode_steps=b.eval_max_steps)
    return pre, ft, ev


def settings(task: str, budget: str, pre, ft, ev: dict) -> dict:
    """What a reused stage must have been made with: the budget and every stage's arguments (``stage_args``;
    paths, which follow the run directory, and resume flags aside)."""
    import hgar_env

    paths = {"data", "out", "checkpoint", "resume", "overwrite", "progress"}
    return {"env_id": hgar_env.env_id(task), "budget": budget, **budget_of(task, budget)._asdict(),
            "pretrain": {k: v for k, v in asdict(pre).items() if k not in paths},
            "finetune": {k: v for k, v in asdict(ft).items() if k not in paths}, "eval": ev}


def run(task: str = "pusht", budget: str = "default", out: str | Path | None = None, overwrite: bool = False) -> Path:
    """Run (or resume) the quickstart; returns the report's path. Ctrl-C raises KeyboardInterrupt with
    the stage it stopped in and what that stage kept."""
    import hgar_env

    args = QuickstartArgs(task, budget, None if out is None else str(out), overwrite)
    env_id, b, out = hgar_env.env_id(task), budget_of(task, budget), Path(args.out)
    pre, ft, ev_kw = stage_args(task, budget, out)
    state = RunState(out, settings(task, budget, pre, ft, ev_kw), overwrite, STATE_FILE, "quickstart")
    minutes = expected_minutes(task, budget)
    expect = f"about {minutes:.0f} min" if minutes >= 1 else "under a minute"
    print(f"hgar quickstart: {env_id}, budget {budget!r}: {expect} on a 2-core CPU "
          f"(more where a policy's episodes run to the time limit); results in {out}", flush=True)
    iterations = f"{b.ft_iterations} iteration{'s' if b.ft_iterations != 1 else ''}"
    pre_ckpt, ft_ckpt = out / "pretrain" / "checkpoint", out / "finetune" / "checkpoint"
    work = [
        Stage("collect", f"collect {b.demos} expert demonstrations", lambda: collect_stage(task, b.demos, out / "demos.zarr"),
              out / "demos.zarr", ("pretrain",)),
        Stage("pretrain", f"pretrain H-GAR (tiny, low-dim, {b.pretrain_steps} steps)", lambda: train_stage(pre),
              pre_ckpt, ("eval_pretrained", "finetune")),
        Stage("eval_pretrained", f"evaluate the pretrained policy ({b.eval_episodes} seeds)",
              lambda: evaluate_stage(pre_ckpt, task, out / "eval_pretrained", ev_kw), out / "eval_pretrained" / "results.json"),
        Stage("finetune", f"fine-tune with {METHODS[ft.algo]} ({iterations} of {b.ft_chunks} chunks)", lambda: train_stage(ft),
              ft_ckpt, ("eval_finetuned",)),
        Stage("eval_finetuned", f"evaluate the fine-tuned policy ({b.eval_episodes} seeds)",
              lambda: evaluate_stage(ft_ckpt, task, out / "eval_finetuned", ev_kw), out / "eval_finetuned" / "results.json"),
        Stage("report", "write the report", lambda: write_report(out, task, budget)),
    ]
    minutes = run_stages(state, work, always=("report",))
    report = out / "report.md"
    print(f"hgar quickstart: done in {minutes:.1f} min; wrote {report}")
    print(f"next: open {report}; `hgar eval --policy {out / 'finetune' / 'checkpoint'} --episodes 200` measures "
          f"the fine-tuned policy on more seeds; `hgar pretrain --help` and `hgar finetune --help` list the knobs")
    return report


def _plot_pretrain(log_csv: Path, out_png: Path) -> Path:
    from hgar_policy.evaluation.report import figure

    with open(log_csv, newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["train/loss"]]
    with figure(out_png) as (_, ax):
        ax.plot([int(r["step"]) for r in rows], [float(r["train/loss"]) for r in rows], lw=1)
        ax.set_xlabel("pretraining step")
        ax.set_ylabel("train/loss (sum of the four)")
        ax.set_yscale("log")
    return out_png


def _metrics_table(before: dict, after: dict, algo: str = "dppo") -> list[str]:
    """Success, score and length before and after fine-tuning, then each stage's rate where the task has
    stages (ALOHA's, in order, each counted with every earlier one done)."""
    stages = list(before["metrics"].get("stage_rates", {}))
    head = "| policy | success rate (95% CI) | score | mean length |" + "".join(f" {s} |" for s in stages)
    lines = [head, "|---" * (4 + len(stages)) + "|"]
    for name, r in (("pretrained (imitation)", before), (f"fine-tuned ({algo})", after)):
        m = r["metrics"]
        lo, hi = m["success_ci95"]
        score = f"{m['score']:.3f}" if "score" in m else "-"
        cells = "".join(f" {m['stage_rates'][s]:.0%} ({m['stage_ci95'][s][0]:.0%}-{m['stage_ci95'][s][1]:.0%}) |"
                        for s in stages)
        lines.append(f"| {name} | {m['success_rate']:.1%} ({lo:.1%}-{hi:.1%}) | {score} | {m['mean_length']:.1f} |{cells}")
    return lines


def _time_table(out: Path) -> list[str]:
    """Each stage's wall time as ``quickstart.json`` recorded it (a stage reused from an earlier run shows
    that run's time)."""
    done = json.loads((out / STATE_FILE).read_text())["done"]
    return ["| " + " | ".join(done) + " |", "|---" * len(done) + "|",
            "| " + " | ".join(f"{d['minutes']:.1f}" for d in done.values()) + " |"]


def write_report(out: Path, task: str, budget: str) -> Path:
    """``report.md``: what was run, the metrics before and after fine-tuning, what they can and cannot
    show, the curves, a video of each policy, the prediction picture, and what to run next."""
    from finetune.train import plot_curve
    from hgar_policy.evaluation.report import summary_line

    import hgar_env

    b = budget_of(task, budget)
    env_id = hgar_env.env_id(task)
    before, after = (json.loads((out / run / "results.json").read_text()) for run in ("eval_pretrained", "eval_finetuned"))
    lines = [f"# hgar quickstart: {env_id}, budget `{budget}`", ""]
    if budget == "smoke":
        lines += ["**A smoke run**: it checks that every stage runs on this machine. Its numbers mean nothing "
                  f"({b.demos} demonstrations, {b.pretrain_steps} pretraining steps, {b.eval_episodes} evaluation "
                  f"episodes cut at {b.eval_max_steps} steps); `hgar quickstart` runs the real budget.", ""]
    plural = "s" if b.ft_iterations != 1 else ""
    algo = json.loads((out / "finetune" / "run.json").read_text())["args"]["algo"]
    limit = b.eval_max_steps or before["max_episode_steps"]
    cap = f"the smoke budget's {limit}" if b.eval_max_steps else f"the env's {limit}"
    lines += [f"Budget: {b.demos} expert demonstrations, {b.pretrain_steps} pretraining steps (tiny preset, low-dim), "
              f"{b.ft_iterations} {algo} iteration{plural} of {b.ft_chunks} chunks, {b.eval_episodes} evaluation seeds from "
              f"{before['seeds']['start']} before and after, episodes of at most {limit} steps ({cap}).", "",
              *_metrics_table(before, after, algo), "", "Run by stage, in minutes of this machine:", "",
              *_time_table(out), "", f"- before: {summary_line(before)}", f"- after: {summary_line(after)}", "",
              "What these numbers can show: how this budget's policy does on these seeds, with the 95 % "
              "(Wilson) interval of its success rate. What they cannot: a difference whose intervals overlap "
              f"is not resolved by {b.eval_episodes} episodes; the tiny model after {b.pretrain_steps} steps is "
              "far from what longer training reaches (docs/policy_results.md).", "", "## Learning curves", ""]
    lines.append(f"![pretrain_loss]({_plot_pretrain(out / 'pretrain' / 'log.csv', out / 'pretrain_loss.png').name})")
    with open(out / "finetune" / "log.csv", newline="") as f:
        iterations = sum(1 for r in csv.DictReader(f) if int(r["iteration"]) >= 1)
    if iterations >= 2:
        lines += ["", f"![finetune_curve]({plot_curve(out / 'finetune' / 'log.csv', out / 'finetune_curve.png').name})"]
    else:
        lines += ["", f"(no fine-tuning curve: the run has {iterations} iteration{'s' if iterations != 1 else ''})"]
    for label, run in (("pretrained", "eval_pretrained"), ("fine-tuned", "eval_finetuned")):
        for video in sorted((out / run).glob("videos/*.gif"))[:1]:
            lines += ["", f"## A {label} episode", "", f"![{video.name}]({run}/videos/{video.name})"]
    if (out / "eval_pretrained" / "prediction.png").exists():
        lines += ["", "## Goal and intermediate prediction (pretrained policy)", "",
                  "![prediction](eval_pretrained/prediction.png)"]
    lines += ["", "## Next", "",
              f"- `hgar eval --policy {out / 'finetune' / 'checkpoint'} --episodes 200`: the fine-tuned policy on more seeds",
              f"- `hgar pretrain --task {task} --data {out / 'demos.zarr'} --steps 8000`: a longer pretraining",
              f"- `hgar finetune --checkpoint {out / 'pretrain' / 'checkpoint'} --minutes 30`: a longer fine-tuning"]
    return write_text(out / "report.md", "\n".join(lines) + "\n")


def cli(args: QuickstartArgs) -> int:
    run(args.task, args.budget, args.out, args.overwrite)
    return 0
