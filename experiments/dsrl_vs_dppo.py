"""DPPO (``hgar finetune``, the refiner's weights) against DSRL (SAC over the refiner's initial noise,
``finetune.dsrl``) from one checkpoint, on the same wall-time budget, side by side.

    python experiments/dsrl_vs_dppo.py runs/pretrain/pusht_lowdim_tiny_1000demos/checkpoint --minutes 30

Each method runs for ``--minutes`` (evaluations included), one after the other, never at once. Both
play the same chunk envs, rewards and training episode seeds, and evaluate on 50 seeds from 100000 as
they go. Then each result is evaluated on ``--episodes`` seeds from ``--seed-start`` (200000: no run
looks at them while it trains). Writes into ``--out``: ``dppo/`` and ``dsrl/`` (the runs), ``eval-*``,
``curves.png`` (training-rollout success against env steps and against wall time, both methods on one
plot, with the in-run evaluations) and ``table.md``. A finished stage is reused; ``--dppo-run`` reuses
an ``hgar finetune`` run made elsewhere (say so when you report it).

A diagnostic of past runs, not a use of the library; it made docs/finetuning.md, DSRL against DPPO
(docs/dsrl_vs_dppo.png).
"""

import argparse
import csv
import json
import subprocess
import sys
from pathlib import Path


def rows(log: Path) -> list[dict]:
    with open(log, newline="") as f:
        return list(csv.DictReader(f))


def curve(log: Path, key: str, window: int = 10) -> tuple[list[float], list[float], list[float]]:
    """(env steps, wall seconds, moving average of ``key``) over the rows that have it."""
    got = [(float(r["train/env_steps"]), float(r["time/elapsed_s"]), float(r[key])) for r in rows(log) if r.get(key)]
    avg = [sum(v for *_, v in got[max(0, i - window + 1): i + 1]) / len(got[max(0, i - window + 1): i + 1])
           for i in range(len(got))]
    return [s for s, _, _ in got], [t for _, t, _ in got], avg


def plot(runs: dict[str, Path], out_png: Path) -> None:
    from hgar_policy.evaluation.report import figure

    with figure(out_png, size=(11, 4), grid=(1, 2)) as (_, ax):
        by_steps, by_time = ax[0, 0], ax[0, 1]
        for name, log in runs.items():
            steps, secs, avg = curve(log, "train/success_rate")
            line = by_steps.plot(steps, avg, label=f"{name}: training rollouts (10-row average)")[0]
            by_time.plot([s / 60 for s in secs], avg, color=line.get_color(), label=name)
            e_steps, e_secs, ev = curve(log, "eval/success_rate", window=1)
            by_steps.plot(e_steps, ev, "o--", color=line.get_color(), label=f"{name}: evaluation, seeds 100000+")
            by_time.plot([s / 60 for s in e_secs], ev, "o--", color=line.get_color())
        by_steps.set(xlabel="env steps", ylabel="success rate", ylim=(0, 1))
        by_time.set(xlabel="wall time, min (this machine)", ylim=(0, 1))
        by_steps.legend(fontsize=7)


def run_dppo(checkpoint: str, minutes: float, eval_episodes: int, out: Path) -> None:
    cmd = [sys.executable, "-m", "hgar_app.cli", "finetune", "--checkpoint", checkpoint, "--algo", "dppo", "--minutes", str(minutes),
           "--iterations", "100000", "--eval-episodes", str(eval_episodes), "--out", str(out), "--no-progress"]
    subprocess.run(cmd, check=True)


def evaluate_both(args, dppo: Path, dsrl: Path) -> dict:
    from stable_baselines3 import SAC

    from finetune.dsrl import deterministic, steer
    from hgar_policy.evaluation.evaluate import evaluate
    from hgar_policy.policy import HGARPolicy

    results = {}
    for name, make in (("pretrained", lambda: HGARPolicy.from_pretrained(args.checkpoint)),
                       ("dppo", lambda: HGARPolicy.from_pretrained(dppo / "checkpoint")),
                       ("dsrl", lambda: steer(deterministic(HGARPolicy.from_pretrained(args.checkpoint)),
                                              SAC.load(dsrl / "noise_policy.zip", device="cpu")))):
        path = args.out / f"eval-{name}" / "results.json"
        if not path.exists():
            evaluate(make(), episodes=args.episodes, seed_start=args.seed_start, videos=0, progress=False,
                     out=path.parent)
        results[name] = json.loads(path.read_text())["metrics"]
    return results


def table(results: dict, runs: dict[str, Path], args) -> str:
    lines = [f"From `{args.checkpoint}`, {args.minutes:g} min each; evaluation on {args.episodes} seeds from "
             f"{args.seed_start}.", "", "| method | env steps | success (95 % CI) | score |", "|---|---|---|---|"]
    for name, m in results.items():
        steps = rows(runs[name])[-1]["train/env_steps"] if name in runs else "0"
        lo, hi = m["success_ci95"]
        lines.append(f"| {name} | {int(float(steps)):,} | {m['success_rate']:.0%} ({lo:.0%}-{hi:.0%}) | "
                     f"{m.get('score', float('nan')):.3f} |")
    return "\n".join(lines) + "\n"


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", help="a low-dim H-GAR checkpoint directory")
    parser.add_argument("--minutes", type=float, default=30.0, help="wall-time budget of each method")
    parser.add_argument("--out", type=Path, default=None, help="default: runs/compare/dsrl-vs-dppo-<run>")
    parser.add_argument("--dppo-run", type=Path, default=None, help="reuse this hgar finetune run for DPPO")
    parser.add_argument("--episodes", type=int, default=100, help="final evaluation episodes")
    parser.add_argument("--seed-start", type=int, default=200000, help="the final evaluation's first seed")
    parser.add_argument("--eval-episodes", type=int, default=50, help="episodes of each in-run evaluation")
    parser.add_argument("--updates-per-chunk", type=float, default=1.0, help="SAC's update-to-data ratio")
    args = parser.parse_args()
    if args.minutes <= 0 or args.episodes < 1 or args.eval_episodes < 1:
        parser.error("--minutes must be positive, --episodes and --eval-episodes at least 1")
    from hgar_policy.runs import run_name

    args.out = args.out or Path("runs/compare") / f"dsrl-vs-dppo-{run_name(args.checkpoint)}"
    args.out.mkdir(parents=True, exist_ok=True)
    dppo = args.dppo_run or args.out / "dppo"
    if not (dppo / "checkpoint" / "config.json").exists():
        run_dppo(args.checkpoint, args.minutes, args.eval_episodes, dppo)
    dsrl = args.out / "dsrl"
    if not (dsrl / "noise_policy.zip").exists():
        from finetune.dsrl import DSRLArgs, train

        train(DSRLArgs(checkpoint=args.checkpoint, out=str(dsrl), minutes=args.minutes, overwrite=True,
                       updates_per_chunk=args.updates_per_chunk, eval_episodes=args.eval_episodes))
    runs = {"dppo": dppo / "log.csv", "dsrl": dsrl / "log.csv"}
    plot(runs, args.out / "curves.png")
    text = table(evaluate_both(args, dppo, dsrl), runs, args)
    (args.out / "table.md").write_text(text)
    print(text + f"wrote {args.out / 'table.md'} and {args.out / 'curves.png'}")


if __name__ == "__main__":
    main()
