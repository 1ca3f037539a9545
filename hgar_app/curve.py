"""``hgar study ... --curve``: each trained variant's learning curve instead of one point.

    hgar study table1 --task pusht --steps 36000 --curve 15 30 60 120 240     # minutes of each variant's training
    hgar study table1 --task pusht --steps 36000 --curve 2000 4000 --curve-unit steps   # another machine's points
    hgar study table1 --task pusht --steps 48000 --lerobot-steps 80000 --curve 15 30 60 120 240   # LeRobot's venv

Each trained variant trains once, to its last point; at each point its training stops with a checkpoint
(``hgar pretrain --minutes`` or ``--stop-at``, its learning-rate schedule still the one that ends at
``--steps``), a copy of that checkpoint is kept under ``<variant>/curve/<point>/``, and it is evaluated on
the study's seeds; then the training resumes. Minutes are the training's own wall clock as its log counts
it (every resume's set-up included, the evaluations not), so a variant that steps faster gets more steps
in the same minutes. Each point records its seconds and steps (``point.json``), so that another machine can
replay the curve by steps. Every point is a stage of the study: an interrupted study resumes at the point
it stopped in, with the earlier points unchanged. ``curve.md``, ``curve.json`` and ``curve.png`` (success
with its 95 % interval against training hours, one line per variant; the reference policies as levels)
are rewritten after each evaluation; the last point is also the variant's row of ``table.md``.

LeRobot's Diffusion Policy (``--lerobot-steps``, its own schedule's end) gets a curve the same way from
its own ``lerobot-train``: its run saves every 200 steps (in steps: at every point), stops at its first
save at or past each point, and resumes from it for the next (``hgar_app.lerobot_run``).
"""

from __future__ import annotations

import json
import shutil
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Callable, NamedTuple

from hgar_app.stages import SKIPPED, Stage, evaluate_stage, write_text


class Point(NamedTuple):
    """One point of a curve: ``target`` minutes or steps of a variant's training."""

    label: str  # its directory: "15min", "step2000"
    target: float


def points_of(args) -> list[Point]:
    """The study's curve points (``--curve``, in ``--curve-unit``), in order."""
    if args.curve_unit == "minutes":
        return [Point(f"{m:g}min", float(m)) for m in args.curve]
    return [Point(f"step{int(s)}", int(s)) for s in args.curve]


def _saved_step(checkpoint: Path) -> int:
    import torch

    from hgar_policy.train import STATE

    if not (checkpoint / STATE).exists():
        return 0
    return int(torch.load(checkpoint / STATE, map_location="cpu", weights_only=True)["step"])


def train_to(pre, point: Point, unit: str, record: Path, snapshot: Path | None) -> None:
    """Train (or resume) the variant whose pretraining arguments are ``pre`` up to ``point``; write its
    seconds and steps to ``record``; copy its checkpoint, less the trainer state, to ``snapshot`` (None: the
    last point, evaluated from the run's own checkpoint)."""
    from hgar_policy.runs import logged_seconds, replace_dir
    from hgar_policy.train import STATE, train as pretrain

    run, checkpoint = Path(pre.out), Path(pre.out) / "checkpoint"
    step = _saved_step(checkpoint)
    resume = step > 0
    so_far = logged_seconds(run / "log.csv", step) if resume else 0.0
    if unit == "minutes" and point.target * 60 > so_far and step < pre.steps:
        pretrain(replace(pre, minutes=(point.target * 60 - so_far) / 60, resume=resume, overwrite=not resume))
    elif unit == "steps" and step < point.target:
        pretrain(replace(pre, stop_at=int(point.target), resume=resume, overwrite=not resume))
    # the training clock at the saved step, as its log row has it (the clock --minutes budgets and a resumed
    # run goes on from), not this call's wall time, which adds the imports of a first call
    seconds = logged_seconds(run / "log.csv", _saved_step(checkpoint))
    if snapshot is not None:
        tmp = Path(tempfile.mkdtemp(prefix=".curve.tmp-", dir=run.parent))
        shutil.copytree(checkpoint, tmp / "checkpoint", ignore=shutil.ignore_patterns(STATE))
        snapshot.parent.mkdir(parents=True, exist_ok=True)
        replace_dir(tmp / "checkpoint", snapshot)
        shutil.rmtree(tmp)
    record.parent.mkdir(parents=True, exist_ok=True)
    write_text(record, json.dumps({"unit": unit, "target": point.target, "seconds": round(seconds, 1),
                                   "steps": _saved_step(checkpoint), "schedule_steps": pre.steps}, indent=1))


def agree(a: dict, b: dict) -> bool:
    """Two evaluations' metrics whose success rates each lie inside the other's 95 % interval."""
    def inside(x: dict, of: dict) -> bool:
        return of["success_ci95"][0] <= x["success_rate"] <= of["success_ci95"][1]

    return inside(a, b) and inside(b, a)


def flat_before(out: Path, slug: str, points: list[Point], k: int) -> tuple[str, str] | None:
    """The first two successive points before point ``k`` whose evaluations agree (``agree``), where a
    ``--curve-until-flat`` curve ends; None while no two do."""
    measured = []
    for point in points[:k]:  # never the last point, whose evaluation is the variant's eval/
        path = out / slug / "curve" / point.label / "eval" / "results.json"
        measured.append(json.loads(path.read_text())["metrics"] if path.exists() else None)
    for j in range(1, k):
        if measured[j - 1] is not None and measured[j] is not None and agree(measured[j - 1], measured[j]):
            return points[j - 1].label, points[j].label
    return None


def _unless_flat(args, out: Path, slug: str, points: list[Point], k: int, work: Callable[[], object]) -> Callable[[], object]:
    """A point's stage: ``work``, or with ``--curve-until-flat`` once two earlier points agree, nothing
    (``SKIPPED``: asked again by the next run, which may train it without the option)."""
    def stage():
        flat = flat_before(out, slug, points, k) if args.curve_until_flat else None
        if flat is None:
            return work()
        print(f"  {slug} agreed at {flat[0]} and {flat[1]}: no {points[k].label} (--curve-until-flat)", flush=True)
        return SKIPPED

    return stage


def row_results(args, out: Path, slug: str) -> Path:
    """Where a variant's table row is read: its ``eval/results.json`` (a curve's last point), or, for a
    ``--curve-until-flat`` curve that ended before it, its last measured point's."""
    final = out / slug / "eval" / "results.json"
    if final.exists() or not (args.curve and args.curve_until_flat):
        return final
    points = points_of(args)
    flat = flat_before(out, slug, points, len(points) - 1)
    return out / slug / "curve" / flat[1] / "eval" / "results.json" if flat else final


def curve_stages(args, variant, slug: str, out: Path, pre, ev_kw: dict, tabulate: Callable[[], object]) -> list[Stage]:
    """A trained variant's stages: for each point, train to it, then evaluate it (the last into the
    variant's ``eval/``, the study table's row) and ``tabulate`` what is measured so far; with
    ``--curve-until-flat``, no point after two successive ones that agree (``flat_before``)."""
    points = points_of(args)
    work = []
    for k, point in enumerate(points):
        last = k == len(points) - 1
        here = out / slug / "curve" / point.label
        checkpoint = Path(pre.out) / "checkpoint" if last else here / "checkpoint"
        eval_dir = out / slug / "eval" if last else here / "eval"
        later = () if last else (f"pretrain {slug} to {points[k + 1].label}",)
        unit = "min" if args.curve_unit == "minutes" else "steps"
        work += [Stage(f"pretrain {slug} to {point.label}",
                       f"pretrain {variant.name} ({variant.ablation}) to {point.target:g} {unit}",
                       _unless_flat(args, out, slug, points, k,
                                    lambda p=point, h=here, last=last: train_to(pre, p, args.curve_unit, h / "point.json",
                                                                                None if last else h / "checkpoint")),
                       checkpoint, (f"eval {slug} at {point.label}", *later)),
                 Stage(f"eval {slug} at {point.label}", f"evaluate {variant.name} at {point.target:g} {unit} "
                       f"({args.episodes} seeds)",
                       _unless_flat(args, out, slug, points, k,
                                    lambda c=checkpoint, e=eval_dir: (evaluate_stage(c, args.task, e, ev_kw), tabulate())),
                       eval_dir / "results.json")]
    return work


def lerobot_to(args, point: Point, data: Path, train_dir: Path, here: Path) -> None:
    """``train_to`` for LeRobot's Diffusion Policy (``hgar_app.lerobot_run``): its run, whose schedule ends at
    ``--lerobot-steps``, trained (or resumed) to its first save at or after ``point``, then stopped; that
    save's model copied to ``here/pretrained_model``, its seconds and step to ``here/point.json``."""
    from hgar_app.budgets import STUDY_BUDGETS
    from hgar_app.lerobot_run import CURVE_SAVE_EVERY, curve_save_every, lerobot_train_to, snapshot

    total = args.lerobot_steps
    if args.curve_unit == "minutes":
        point_at = dict(seconds=point.target * 60, save_every=min(CURVE_SAVE_EVERY, total))
    else:
        point_at = dict(step=int(point.target), save_every=curve_save_every([int(c) for c in args.curve], total))
    seconds, save = lerobot_train_to(data, train_dir, total, STUDY_BUDGETS[args.budget].lerobot,
                                     train_dir.with_name(train_dir.name + ".log"), workers=args.lerobot_workers,
                                     **point_at)
    snapshot(save, here / "pretrained_model")
    write_text(here / "point.json", json.dumps({"unit": args.curve_unit, "target": point.target, "seconds": seconds,
                                                "steps": int(save.name), "schedule_steps": total}, indent=1))


def lerobot_curve_stages(args, variant, slug: str, out: Path, data: Path, train_dir: Path, ev_kw: dict,
                         tabulate: Callable[[], object]) -> list[Stage]:
    """``curve_stages`` for LeRobot's Diffusion Policy: for each point, train its run to it (``lerobot_to``),
    then evaluate that point's copy of the model through ``hgar eval --policy lerobot:DIR`` (the last
    point's into the variant's ``eval/``, the study table's row)."""
    points = points_of(args)
    unit = "min" if args.curve_unit == "minutes" else "steps"
    work = []
    for k, point in enumerate(points):
        last = k == len(points) - 1
        here = out / slug / "curve" / point.label
        eval_dir = out / slug / "eval" if last else here / "eval"
        later = () if last else (f"pretrain {slug} to {points[k + 1].label}",)
        work += [Stage(f"pretrain {slug} to {point.label}",
                       f"train {variant.name} with lerobot-train to {point.target:g} {unit} "
                       f"(its schedule: {args.lerobot_steps} steps)",
                       _unless_flat(args, out, slug, points, k, lambda p=point, h=here: lerobot_to(args, p, data, train_dir, h)),
                       here / "pretrained_model", (f"eval {slug} at {point.label}", *later)),
                 Stage(f"eval {slug} at {point.label}", f"evaluate {variant.name} at {point.target:g} {unit} "
                       f"({args.episodes} seeds)",
                       _unless_flat(args, out, slug, points, k,
                                    lambda h=here, e=eval_dir: (evaluate_stage(f"lerobot:{h / 'pretrained_model'}",
                                                                               args.task, e, ev_kw), tabulate())),
                       eval_dir / "results.json")]
    return work


def curve_rows(args, out: Path, variants: list[tuple[str, str, bool]]) -> list[dict]:
    """Every trained variant's points (measured or not yet) and every reference policy's level;
    ``variants``: (name, directory, trained) of each."""
    found = []
    for name, slug, trained in variants:
        if not trained:
            path = out / slug / "eval" / "results.json"
            r = json.loads(path.read_text())["metrics"] if path.exists() else None
            found.append({"variant": name, "point": None, "seconds": None, "steps": None, **_figures(r)})
            continue
        points = points_of(args)
        for k, point in enumerate(points):
            here = out / slug / "curve" / point.label
            path = (out / slug / "eval" if k == len(points) - 1 else here / "eval") / "results.json"
            record = json.loads((here / "point.json").read_text()) if (here / "point.json").exists() else {}
            r = json.loads(path.read_text())["metrics"] if path.exists() else None
            flat = flat_before(out, slug, points, k) if args.curve_until_flat and r is None else None
            found.append({"variant": name, "point": point.label, "seconds": record.get("seconds"),
                          "steps": record.get("steps"), **_figures(r), "flat_after": list(flat) if flat else None})
    return found


def _figures(metrics: dict | None) -> dict:
    if metrics is None:
        return {"success": None, "success_ci95": None, "score": None}
    return {"success": metrics["success_rate"], "success_ci95": metrics["success_ci95"], "score": metrics.get("score")}


def write_curve(args, out: Path, variants: list[tuple[str, str, bool]], title: str, reproduce: str) -> Path:
    """``curve.md``, ``curve.json`` and ``curve.png`` from what is measured so far (``curve_rows``)."""
    from hgar_policy.evaluation.report import figure

    rows = curve_rows(args, out, variants)
    lines = [f"# hgar study {args.name} as learning curves: {title}", "",
             f"{args.task}, {args.obs_mode}; {args.demos} demonstrations; each trained variant's learning-rate "
             f"schedule ends at {args.steps} steps"
             + (f" (LeRobot's Diffusion Policy's at {args.lerobot_steps} of its own)" if args.lerobot_steps else "")
             + f"; evaluated at {', '.join(p.label for p in points_of(args))} of its "
             f"own training, {args.episodes} seeds from {args.seed_start} each.", "",
             "| variant | point | training minutes | steps | success (95 % CI) | score |", "|---|---|---|---|---|---|"]
    for r in rows:
        minutes = "-" if r["seconds"] is None else f"{r['seconds'] / 60:.1f}"
        steps = "-" if r["steps"] is None else str(r["steps"])
        if r.get("flat_after"):
            first, second = r["flat_after"]
            lines.append(f"| {r['variant']} | {r['point']} | - | - | not trained: {first} and {second} agree | - |")
            continue
        if r["success"] is None:
            lines.append(f"| {r['variant']} | {r['point'] or '-'} | {minutes} | {steps} | not evaluated yet | - |")
            continue
        lo, hi = r["success_ci95"]
        score = "-" if r["score"] is None else f"{r['score']:.3f}"
        lines.append(f"| {r['variant']} | {r['point'] or 'reference'} | {minutes} | {steps} | "
                     f"{r['success']:.0%} ({lo:.0%}-{hi:.0%}) | {score} |")
    lines += ["", f"Reproduce: `{reproduce}`", "", "![curve](curve.png)"]
    with figure(out / "curve.png") as (_, ax):
        for i, name in enumerate(dict.fromkeys(r["variant"] for r in rows)):
            mine = [r for r in rows if r["variant"] == name and r["success"] is not None]
            if not mine:
                continue
            if mine[0]["point"] is None:  # a reference policy: its level
                ax.axhline(mine[0]["success"], ls="--", lw=1, color=f"C{i}", label=name)
                continue
            mine = [r for r in mine if r["seconds"] is not None]
            x = [r["seconds"] / 3600 for r in mine]
            y = [r["success"] for r in mine]
            err = [[max(0, r["success"] - r["success_ci95"][0]) for r in mine],
                   [max(0, r["success_ci95"][1] - r["success"]) for r in mine]]
            ax.errorbar(x, y, yerr=err, fmt="o-", capsize=3, color=f"C{i}", label=name)
        ax.set_xlabel("training hours (this machine)")
        ax.set_ylabel(f"success rate, {args.episodes} seeds (95 % CI)")
        ax.set_ylim(0, 1)
        if rows:
            ax.legend(fontsize=7)
    write_text(out / "curve.json", json.dumps(rows, indent=1))
    return write_text(out / "curve.md", "\n".join(lines) + "\n")
