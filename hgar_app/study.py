"""``hgar study``: train and evaluate a named set of variants on one task at one budget; one table, one plot.

    hgar study table4 --task pusht-m                  # runs/study/table4-pusht-m: Table 4's rows
    hgar study table1 --task pusht --steps 6600       # H-GAR against a UVA-like model and the scale's ends
    hgar study ablations --task pusht-m               # Tables 4, 5 and 6 in one run: each ablation trained once
    hgar study paper --task pusht-m --lerobot-steps 4200   # Tables 1, 4, 5 and 6 in one run (LeRobot's venv)
    hgar study table6 --budget smoke                  # every stage on a tiny budget (its numbers mean nothing)

A study is the paper's table as a list of variants (``STUDIES``): H-GAR ablations (``hgar pretrain
--ablation``) trained on the same demonstrations for the same number of steps, and reference policies
(the scripted expert, the random policy) evaluated on the same seeds. Each variant's pretraining and
evaluation are stages of the run directory's ``study.json``: a stage done under the same settings is
skipped, an interrupted pretraining resumes from its checkpoint, and a directory made with other
settings is refused (``--overwrite`` starts it again). Each evaluation, and the last stage, write
``table.md`` (success with its 95 % Wilson interval, score with a 95 % bootstrap interval and its paired
difference from H-GAR's on the same seeds; the rows not evaluated yet say so) and ``table.png``.
``ablations`` runs Tables 4, 5 and 6 as one study: the full model, which is a row of each, is trained
and evaluated once, and ``table.md`` holds the three tables; ``paper`` adds Table 1, whose UVA-like row is Table 4's model without GOS and IAAR, also trained once.

On PushT-M the low-dim variants train in the goal frame (``hgar pretrain --goal-frame``) unless
``--no-goal-frame``: there the same 2,000 demonstrations gave 32 % success in 6,600 steps against 9 % in
13,000 steps in the table frame (docs/policy_results.md), and ablations measured near 0 % tell nothing apart.
"""

from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import ClassVar, Literal, NamedTuple

from hgar_app.budgets import STUDY_BUDGETS
from hgar_app.curve import curve_stages, lerobot_curve_stages, points_of, row_results, write_curve
from hgar_app.stages import RunState, Stage, collect_stage, evaluate_stage, run_stages, train_stage, write_text
from hgar_env.errors import UserError
from hgar_env.seeds import EVAL

STATE_FILE = "study.json"


class Variant(NamedTuple):
    """One row: an H-GAR ablation (``hgar_policy.config.ABLATIONS``) to train, a LeRobot policy type to
    train with LeRobot's own code, or a reference policy."""
    name: str
    ablation: str | None = None  # None: ``policy`` is evaluated as it is
    policy: str | None = None  # "expert" or "random"
    paper: str = ""  # what the paper's table reports for this row
    lerobot: str | None = None  # a LeRobot policy type ("diffusion"), trained by lerobot-train


DIFFUSION_POLICY = Variant("Diffusion Policy (LeRobot)", lerobot="diffusion",
                           paper="Diffusion Policy-C: PushT 0.91, PushT-M 0.68")


# The paper's tables (H-GAR, arXiv:2511.17079): the rows each compares, with its figures for reference.
STUDIES = {
    "table1": ("Table 1: H-GAR against a UVA-like model (H-GAR without GOS and IAAR, the paper's own account of "
               "the difference) and the ends of the scale; with --lerobot-steps, LeRobot's Diffusion Policy too", [
                   Variant("scripted expert", policy="expert"),
                   Variant("H-GAR", "full", paper="PushT 0.99, PushT-M 0.90"),
                   Variant("UVA-like (no GOS, no IAAR)", "no-gos-no-iaar", paper="UVA: PushT 0.96, PushT-M 0.85"),
                   Variant("random", policy="random")]),
    "table4": ("Table 4: the model's components", [
        Variant("H-GAR (GOS, IAAR with the bank)", "full"),
        Variant("no GOS, no IAAR", "no-gos-no-iaar"),
        Variant("GOS only", "gos-only"),
        Variant("GOS + IAAR without the bank", "iaar-no-bank")]),
    "table5": ("Table 5: what GOS is conditioned on", [
        Variant("goal frame", "full"),
        Variant("a random intermediate frame", "goal-random-frame"),
        Variant("uniform intermediate frames", "goal-uniform-frames")]),
    "table6": ("Table 6: the memory bank's strategy and size", [
        Variant("similarity, 32", "full"), Variant("FIFO, 32", "bank-fifo"), Variant("random, 32", "bank-random"),
        Variant("similarity, 8", "bank-8"), Variant("similarity, 16", "bank-16"), Variant("similarity, 64", "bank-64")]),
}
# The paper's PushT / PushT-M figures for the rows of Tables 4 to 6 (Table 1's rows carry theirs as
# ``Variant.paper``); shown beside ours, never a setting of the study.
PAPER_FIGURES = {
    "table4": {"full": "PushT 0.99, PushT-M 0.90", "no-gos-no-iaar": "PushT 0.90, PushT-M 0.78",
               "gos-only": "PushT 0.92, PushT-M 0.82", "iaar-no-bank": "PushT 0.96, PushT-M 0.87"},
    "table5": {"full": "PushT 0.99, PushT-M 0.90", "goal-random-frame": "PushT 0.95, PushT-M 0.86",
               "goal-uniform-frames": "PushT 0.96, PushT-M 0.83"},
    "table6": {"full": "PushT 0.99, PushT-M 0.90 (size 32: 0.98, 0.90)", "bank-fifo": "PushT 0.97, PushT-M 0.88",
               "bank-random": "PushT 0.95, PushT-M 0.86", "bank-8": "PushT 0.96, PushT-M 0.88",
               "bank-16": "PushT 0.97, PushT-M 0.88", "bank-64": "PushT 0.99, PushT-M 0.89"},
}
# several tables run as one study (their shared rows trained once): name -> the tables
COMBINED = {"ablations": ("table4", "table5", "table6"), "paper": ("table1", "table4", "table5", "table6")}
StudyName = Literal[tuple(STUDIES) + tuple(COMBINED)]


@dataclass
class StudyArgs:
    """``hgar study``'s options."""

    # the options --help shows first; the others are under "advanced options"
    COMMON: ClassVar[tuple[str, ...]] = ("name", "task", "budget", "obs_mode", "out", "overwrite")

    name: StudyName = field(metadata={"positional": True})
    """table1 (H-GAR, UVA-like, expert, random), table4 (components), table5 (GOS's frame), table6 (the bank), ablations (4-6), paper (1, 4-6)"""
    task: str = "pusht-m"
    """task name or env id"""
    budget: Literal["default", "smoke"] = "default"
    """default: 1,000 demonstrations, 6,600 steps per variant, 100 evaluation seeds; smoke: every stage on a tiny budget"""
    steps: int | None = None
    """pretraining steps per variant (default: the budget's)"""
    demos: int | None = None
    """expert demonstrations, shared by every variant (default: the budget's)"""
    episodes: int | None = None
    """evaluation seeds per variant, from --seed-start (default: the budget's)"""
    seed_start: int = EVAL
    """first evaluation seed"""
    seed: int = 0
    """the trained variants' training seed (hgar pretrain --seed): another seed of the same study tells a
    variant's cost from one run's"""
    variants: tuple[str, ...] | None = None
    """only these of the study's rows, by ablation (full, iaar-no-bank, ...), expert, random or lerobot:diffusion (default: all)"""
    obs_mode: Literal["lowdim", "pixels"] = "lowdim"
    """what the policies observe"""
    goal_frame: bool | None = None
    """train PushT-M's low-dim variants in the goal frame (hgar pretrain's default there; --no-goal-frame: the table frame)"""
    num_envs: int = 2
    """envs per evaluation"""
    lerobot_steps: int = 0
    """table1: also train LeRobot's Diffusion Policy for this many steps with lerobot-train (in LeRobot's venv); 0: none"""
    lerobot_workers: int = 0
    """--lerobot-steps: lerobot-train's data-loading processes (its --num_workers); 0 loads in its training process"""
    curve: tuple[float, ...] | None = None
    """learning curves: evaluate each trained variant at these points of its own training (in --curve-unit), e.g. 15 30 60 120 240; needs --steps, the schedule's end"""
    curve_unit: Literal["minutes", "steps"] = "minutes"
    """what --curve counts: minutes of each variant's training on this machine, or its optimiser steps (another machine's points)"""
    curve_until_flat: bool = False
    """--curve: end a variant's curve once two successive points agree (each inside the other's 95 % interval); may change on resume"""
    out: str | None = None
    """run directory (default: runs/study/<name>-<task>, or <name>-<task>-<budget> for other budgets)"""
    overwrite: bool = False
    """start the study in --out again from nothing (needed when it holds one with other settings)"""

    def __post_init__(self):
        import hgar_env

        hgar_env.env_id(self.task)  # UserError naming the valid tasks
        if self.curve is not None:
            self._check_curve()
        elif self.curve_until_flat:
            raise UserError("--curve-until-flat ends a learning curve early: give --curve too")
        b = STUDY_BUDGETS[self.budget]
        self.steps, self.demos = self.steps or b.steps, self.demos or b.demos
        self.episodes = self.episodes or b.episodes
        for name in ("steps", "demos", "episodes", "num_envs"):
            if getattr(self, name) < 1:
                raise UserError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(self, name)}")
        if self.lerobot_steps < 0 or (self.lerobot_steps and "table1" not in COMBINED.get(self.name, (self.name,))):
            raise UserError(f"--lerobot-steps adds Table 1's Diffusion Policy row: 0 or more, for table1 and paper "
                            f"only (got {self.lerobot_steps} for {self.name})")
        if self.lerobot_workers < 0:
            raise UserError(f"--lerobot-workers must be 0 or more, got {self.lerobot_workers}")
        if self.variants is not None:
            known = [_key(v) for v in variants_of(replace(self, variants=None))]
            unknown = [v for v in self.variants if v not in known]
            if unknown or not self.variants:
                raise UserError(f"--variants takes rows of {self.name}: {', '.join(known)}; got "
                                f"{' '.join(self.variants) or 'none'}")
        from hgar_policy.train import goal_frame_applies

        if self.goal_frame and not goal_frame_applies(self.task, self.obs_mode):
            raise UserError("--goal-frame is for --obs-mode lowdim on pusht-m")
        if self.goal_frame is None:
            self.goal_frame = goal_frame_applies(self.task, self.obs_mode)
        if self.out is None:
            suffix = "" if self.budget == "default" else f"-{self.budget}"
            self.out = f"runs/study/{self.name}-{self.task}{suffix}"


    def _check_curve(self) -> None:
        curve = list(self.curve)
        if self.steps is None:
            raise UserError("--curve needs --steps: the optimiser steps where each variant's learning-rate schedule "
                            "ends (H-GAR tiny trains about 2.4 steps/s on 2 cores: 4 hours is about 35,000)")
        if not curve or curve != sorted(set(curve)) or curve[0] <= 0:
            raise UserError(f"--curve takes increasing positive points, got {' '.join(f'{c:g}' for c in curve)}")
        if self.curve_unit == "steps" and (any(c != int(c) for c in curve) or curve[-1] > self.steps):
            raise UserError(f"--curve in steps takes whole steps up to --steps {self.steps}, got "
                            f"{' '.join(f'{c:g}' for c in curve)}")
        if self.lerobot_steps and self.curve_unit == "steps" and curve[-1] > self.lerobot_steps:
            raise UserError(f"--curve in steps takes whole steps up to --lerobot-steps {self.lerobot_steps} too, got "
                            f"{' '.join(f'{c:g}' for c in curve)}")


def _slug(name: str) -> str:
    """A variant's directory name: its name in lower case, each run of other characters one dash."""
    return re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")


def stage_args(args: StudyArgs, variant: Variant):
    """A trained variant's pretraining arguments."""
    from hgar_policy.train import TrainArgs

    out = Path(args.out)
    # float32, as the README's pretraining rows, so that a step budget reproduces a figure anywhere; no bank
    # dropout (pretraining's default where a bank is kept): the paper's tables compare its models as it trains them
    return TrainArgs(task=args.task, data=str(out / "demos.zarr"), out=str(out / _slug(variant.name) / "pretrain"),
                     obs_mode=args.obs_mode, goal_frame=args.goal_frame, ablation=variant.ablation, steps=args.steps,
                     val_every=max(1, args.steps // 4), amp=False, progress=False, bank_dropout=0.0, seed=args.seed)


def title_of(name: str) -> str:
    if name in COMBINED:
        return "; ".join(STUDIES[t][0] for t in COMBINED[name]) + " (each ablation trained once)"
    return STUDIES[name][0]


def table_variants(args: StudyArgs, table: str) -> list[Variant]:
    """One table's rows: Table 1's with the Diffusion Policy's when ``--lerobot-steps`` asks for it; with
    ``--variants``, those alone."""
    rows = STUDIES[table][1] + ([DIFFUSION_POLICY] if table == "table1" and args.lerobot_steps else [])
    return [v for v in rows if args.variants is None or _key(v) in args.variants]


def variants_of(args: StudyArgs) -> list[Variant]:
    """The study's variants; for a combined study, each ablation once, under the name its first table gives it."""
    seen = {}
    for table in COMBINED.get(args.name, (args.name,)):
        for v in table_variants(args, table):
            seen.setdefault(_key(v), v)
    return list(seen.values())


def lerobot_train_stage(args: StudyArgs, data: Path, out: Path) -> None:
    """The study's Diffusion Policy row: ``lerobot_train`` for ``--lerobot-steps`` at the budget's size,
    saved every tenth of its steps, so that an interrupted run resumes from its last save."""
    from hgar_app.lerobot_run import lerobot_train

    lerobot_train(data, out, args.lerobot_steps, STUDY_BUDGETS[args.budget].lerobot, out.with_name(out.name + ".log"),
                  save_every=max(1, args.lerobot_steps // 10), workers=args.lerobot_workers)


def _lerobot_stages(args: StudyArgs, out: Path, v: Variant, slug: str, ev_kw: dict) -> list[Stage]:
    """The Diffusion Policy row's stages: the export, then its training and evaluation (with ``--curve``,
    at each point)."""
    from hgar_env.data.export import ExportArgs
    from hgar_env.data.lerobot_format import export_lerobot

    data, train_dir = out / "demos-lerobot", out / slug / "lerobot-train"
    export = ExportArgs(data=str(out / "demos.zarr"), format="lerobot", out=str(data), overwrite=True,
                        images=args.obs_mode == "pixels", env_state=args.obs_mode == "lowdim", progress=False)
    model = train_dir / "checkpoints" / "last" / "pretrained_model"
    if args.curve:
        stages = lerobot_curve_stages(args, v, slug, out, data, train_dir, ev_kw, lambda: tabulate(args, out))
        readers = tuple(s.name for s in stages if s.name.startswith("pretrain "))  # every point's training reads it
        return [Stage("export lerobot", "export the demonstrations to LeRobot's format", lambda: export_lerobot(export),
                      data, readers), *stages]
    return [Stage("export lerobot", "export the demonstrations to LeRobot's format", lambda: export_lerobot(export),
                  data, (f"pretrain {slug}",)),
            Stage(f"pretrain {slug}", f"train {v.name} ({args.lerobot_steps} lerobot-train steps)",
                  lambda: lerobot_train_stage(args, data, train_dir), model, (f"eval {slug}",)),
            Stage(f"eval {slug}", f"evaluate {v.name} ({args.episodes} seeds)",
                  lambda: _evaluate_and_tabulate(f"lerobot:{model}", args, out / slug / "eval", ev_kw, out),
                  out / slug / "eval" / "results.json")]


def _evaluate_and_tabulate(policy: str, args: StudyArgs, eval_dir: Path, ev_kw: dict, out: Path) -> None:
    """One variant's evaluation, then the table of every variant evaluated so far: a study of many hours
    shows where it stands after each row."""
    evaluate_stage(policy, args.task, eval_dir, ev_kw)
    tabulate(args, out)


def tabulate(args: StudyArgs, out: Path) -> None:
    """The table, and with ``--curve`` the curves, of what is measured so far."""
    write_table(args, out)
    if args.curve:
        variants = [(v.name, _slug(v.name), v.policy is None) for v in variants_of(args)]
        write_curve(args, out, variants, title_of(args.name), command(args))


def run(args: StudyArgs) -> Path:
    """Run (or resume) the study; returns the table's path."""
    import hgar_env

    name, out = args.name, Path(args.out)
    title = title_of(name)
    variants = variants_of(args)
    b = STUDY_BUDGETS[args.budget]
    ev_kw = dict(episodes=args.episodes, seed_start=args.seed_start, num_envs=args.num_envs, videos=0,
                 progress=False, max_episode_steps=b.max_steps)
    # the goal frame is a setting on PushT-M's low-dim observations only (elsewhere there is nothing to map)
    # the options at their defaults that a study made before them did not record, so that it still matches
    unset = tuple(k for k in ("lerobot_workers", "seed", "variants") if getattr(args, k) in (0, None))
    # where a curve may end (--curve-until-flat) leaves every point measured as it is: a resumed study may change it
    skip = ("out", "overwrite", "name", "curve_until_flat") + (() if args.goal_frame else ("goal_frame",)) + unset
    settings = {"study": name, "env_id": hgar_env.env_id(args.task),
                **{k: list(v) if isinstance(v, tuple) else v for k, v in asdict(args).items() if k not in skip},
                **({"lerobot_options": list(b.lerobot)} if args.lerobot_steps else {}),
                "eval": ev_kw, "variants": [v._asdict() for v in variants]}
    state = RunState(out, settings, args.overwrite, STATE_FILE, "study")
    print(f"hgar study {name}: {title}; {len(variants)} variants on {settings['env_id']} "
          f"({args.demos} demonstrations, {args.steps} pretraining steps each, {args.episodes} seeds); in {out}",
          flush=True)
    work, readers = [], []  # readers: the stages that read the demonstrations
    for v in variants:
        slug = _slug(v.name)
        policy = v.policy or str(out / slug / "pretrain" / "checkpoint")
        if v.ablation is not None and args.curve:
            work += curve_stages(args, v, slug, out, stage_args(args, v), ev_kw, lambda: tabulate(args, out))
            readers += [f"pretrain {slug} to {p.label}" for p in points_of(args)]
            continue
        if v.ablation is not None:
            pre = stage_args(args, v)
            work.append(Stage(f"pretrain {slug}", f"pretrain {v.name} ({v.ablation}, {args.steps} steps)",
                              lambda pre=pre: train_stage(pre), Path(policy), (f"eval {slug}",)))
            readers.append(f"pretrain {slug}")
        elif v.lerobot is not None:
            stages = _lerobot_stages(args, out, v, slug, ev_kw)
            work += stages
            readers.append(stages[0].name)  # the export; lerobot-train reads what it wrote
            continue
        work.append(Stage(f"eval {slug}", f"evaluate {v.name} ({args.episodes} seeds)",
                          lambda p=policy, s=slug: _evaluate_and_tabulate(p, args, out / s / "eval", ev_kw, out),
                          out / slug / "eval" / "results.json"))
    work = [Stage("collect", f"collect {args.demos} expert demonstrations",
                  lambda: collect_stage(args.task, args.demos, out / "demos.zarr"), out / "demos.zarr", tuple(readers)),
            *work, Stage("table", "write the table", lambda: tabulate(args, out))]
    minutes = run_stages(state, work, always=("table",))
    curves = f", {out / 'curve.md'} and {out / 'curve.png'}" if args.curve else ""
    print(f"hgar study {name}: done in {minutes:.1f} min; wrote {out / 'table.md'}, {out / 'table.png'}{curves}")
    return out / "table.md"


def bootstrap_ci(values, n: int = 2000, seed: int = 0) -> tuple[float, float]:
    """95 % percentile bootstrap interval of the mean of ``values`` (fixed resamples: reproducible)."""
    import numpy as np

    x = np.asarray(values, dtype=np.float64)
    means = x[np.random.default_rng(seed).integers(0, len(x), (n, len(x)))].mean(axis=1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def _key(v: Variant) -> str:
    return v.ablation or v.policy or f"lerobot:{v.lerobot}"


def rows(args: StudyArgs, out: Path, table: str | None = None) -> list[dict]:
    """The figures of ``table``'s rows (default: every variant of the study) from their evaluations'
    results.json; a table of a combined study reads each row from the study's variant of the same
    ablation. A variant not evaluated yet is a row without figures. Each evaluated row's score is also compared with H-GAR's (the ``full``
    row) seed by seed: the mean of the paired differences over their common seeds, with a 95 % bootstrap
    interval (the variants share their evaluation seeds, so this tells apart rows whose own intervals
    overlap)."""
    trained = {_key(v): v for v in variants_of(args)}
    variants = table_variants(args, table) if table else variants_of(args)
    paper = PAPER_FIGURES.get(table or args.name, {})
    results = {}
    for v in variants:
        path = row_results(args, out, _slug(trained[_key(v)].name))
        results[_key(v)] = json.loads(path.read_text()) if path.exists() else None
    by_seed = {k: {e["seed"]: e["score"] for e in r["episodes"]} for k, r in results.items()
               if r is not None and "score" in r["metrics"]}
    found = []
    for v in variants:
        row = {"variant": v.name, "ablation": _key(v), "episodes": 0, "success": None, "success_ci95": None,
               "score": None, "score_ci95": None, "score_minus_full": None, "score_minus_full_ci95": None,
               "paper": paper.get(_key(v), v.paper)}
        r = results[_key(v)]
        if r is not None:
            m = r["metrics"]
            row.update(episodes=m["episodes"], success=m["success_rate"], success_ci95=m["success_ci95"])
            if _key(v) in by_seed:
                scores = by_seed[_key(v)]
                row.update(score=m["score"], score_ci95=bootstrap_ci(list(scores.values())))
                full = by_seed.get("full")
                common = sorted(set(scores) & set(full)) if full is not None and _key(v) != "full" else []
                if common:
                    diffs = [scores[s] - full[s] for s in common]
                    row.update(score_minus_full=sum(diffs) / len(diffs), score_minus_full_ci95=bootstrap_ci(diffs))
        found.append(row)
    return found


def _markdown(table: list[dict]) -> list[str]:
    lines = ["| variant | ablation | success (95 % CI) | score (95 % CI) | score minus H-GAR's, paired (95 % CI) "
             "| the paper |", "|---|---|---|---|---|---|"]
    for r in table:
        if r["success"] is None:
            lines.append(f"| {r['variant']} | `{r['ablation']}` | not evaluated yet | - | - | {r['paper'] or '-'} |")
            continue
        lo, hi = r["success_ci95"]
        score = f"{r['score']:.3f} ({r['score_ci95'][0]:.3f}-{r['score_ci95'][1]:.3f})" if r["score"] is not None else "-"
        d = r["score_minus_full"]
        paired = (f"{d:+.3f} ({r['score_minus_full_ci95'][0]:+.3f} to {r['score_minus_full_ci95'][1]:+.3f})"
                  if d is not None else "-")
        lines.append(f"| {r['variant']} | `{r['ablation']}` | {r['success']:.0%} ({lo:.0%}-{hi:.0%}) | {score} | "
                     f"{paired} | {r['paper'] or '-'} |")
    return lines


def command(args: StudyArgs) -> str:
    """The command that reproduces ``args``'s study."""
    from hgar_policy.train import goal_frame_applies

    default_frame = goal_frame_applies(args.task, args.obs_mode)
    return (f"hgar study {args.name} --task {args.task} --budget {args.budget} --steps {args.steps} "
            f"--demos {args.demos} --episodes {args.episodes} --obs-mode {args.obs_mode}"
            + (" --no-goal-frame" if default_frame and not args.goal_frame else "")
            + (f" --lerobot-steps {args.lerobot_steps}" if args.lerobot_steps else "")
            + (f" --lerobot-workers {args.lerobot_workers}" if args.lerobot_workers else "")
            + (f" --seed {args.seed}" if args.seed else "")
            + (f" --variants {' '.join(args.variants)}" if args.variants else "")
            + (f" --curve {' '.join(f'{c:g}' for c in args.curve)} --curve-unit {args.curve_unit}" if args.curve else "")
            + (" --curve-until-flat" if args.curve_until_flat else ""))


def write_table(args: StudyArgs, out: Path) -> Path:
    """``table.md`` and ``table.png``: every variant's success and score with their intervals."""
    from hgar_policy.evaluation.report import figure

    table = rows(args, out)
    done = [r for r in table if r["success"] is not None]
    frame = ", in the goal frame" if args.goal_frame else ""
    lines = [f"# hgar study {args.name}: {title_of(args.name)}", "",
             f"{args.task}, {args.obs_mode}{frame}; {args.demos} demonstrations, {args.steps} pretraining steps per "
             f"trained variant (tiny preset, float32{f', training seed {args.seed}' if args.seed else ''}), "
             f"{args.episodes} evaluation seeds from {args.seed_start}.", ""]
    if args.budget == "smoke":
        lines += ["**A smoke run**: it checks that every stage runs; its numbers mean nothing.", ""]
    if args.lerobot_steps:
        lines += [f"LeRobot's Diffusion Policy: {args.lerobot_steps} steps of `lerobot-train` with "
                  f"{' '.join(STUDY_BUDGETS[args.budget].lerobot)} (its output in `{_slug(DIFFUSION_POLICY.name)}/`).", ""]
    if args.name in COMBINED:
        for name in COMBINED[args.name]:
            lines += [f"## {STUDIES[name][0]}", "", *_markdown(rows(args, out, name)), ""]
    else:
        lines += [*_markdown(table), ""]
    lines += ["Two rows whose own intervals overlap are not told apart by them; the paired difference from H-GAR's "
              "score, seed by seed on the same seeds, tells more: an interval that excludes 0 does.", "",
              f"Reproduce: `{command(args)}`", "", "![table](table.png)"]
    with figure(out / "table.png") as (_, ax):
        y = list(range(len(done)))[::-1]
        for yi, r in zip(y, done):
            lo, hi = r["success_ci95"]
            # clipped at 0: an interval saved before wilson() was exact at 1 ends at 1 - 1e-16
            ax.errorbar(r["success"], yi, xerr=[[max(0, r["success"] - lo)], [max(0, hi - r["success"])]], fmt="o", color="C0",
                        capsize=3, label="success (95 % CI)" if yi == y[0] else None)
            if r["score"] is not None:
                slo, shi = r["score_ci95"]
                ax.errorbar(r["score"], yi - 0.2, xerr=[[max(0, r["score"] - slo)], [max(0, shi - r["score"])]], fmt="s", color="C1",
                            capsize=3, label="score (95 % CI)" if yi == y[0] else None)
        ax.set_yticks(y, [r["variant"] for r in done], fontsize=7)
        ax.set_xlim(0, 1)
        ax.set_xlabel(f"{args.task}, {args.episodes} seeds")
        if done:
            ax.legend(fontsize=7)
    write_text(out / "table.json", json.dumps(table, indent=1))
    return write_text(out / "table.md", "\n".join(lines) + "\n")


def cli(args: StudyArgs) -> int:
    run(args)
    return 0
