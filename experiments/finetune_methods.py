"""Fine-tuning methods side by side: success (95 % interval) against wall-clock minutes and env steps.

    python experiments/finetune_methods.py --run dppo=runs/finetune/pusht1000-dppo --run qc=runs/finetune/pusht1000-qc \
        --out docs/finetune_methods_pusht.png

Each ``--run NAME=DIR`` is an ``hgar finetune`` run directory (any ``--algo``, from the same checkpoint
for a fair comparison). Its in-run evaluations (``eval/success_rate`` of log.csv, on its
``--eval-episodes`` seeds from 100000, the pretrained policy's at 0) are drawn with their Wilson 95 %
intervals, against the log's wall-clock minutes (left) and env steps (right). With ``--final NAME=DIR``
(an ``hgar eval`` directory of that run's saved policy on other seeds), its figure is marked where the
run ended.
Also prints each run's split of wall time into collection, update and evaluation.

A diagnostic of past runs, not a use of the library; it made docs/finetuning.md's method plot.
"""

import argparse
import csv
import json
from pathlib import Path


def evaluations(run: Path) -> list[tuple[float, int, float, int]]:
    """(minutes, env steps, success, episodes) of each in-run evaluation of ``run``."""
    args = json.loads((run / "run.json").read_text())["args"]
    with open(run / "log.csv", newline="") as f:
        return [(float(r["time/elapsed_s"]) / 60, int(float(r["train/env_steps"])), float(r["eval/success_rate"]),
                 int(args["eval_episodes"])) for r in csv.DictReader(f) if r["eval/success_rate"] != ""]


def end(run: Path) -> tuple[float, int]:
    """(minutes, env steps) at the run's last logged iteration: where its saved checkpoint was made."""
    with open(run / "log.csv", newline="") as f:
        last = list(csv.DictReader(f))[-1]
    return float(last["time/elapsed_s"]) / 60, int(float(last["train/env_steps"]))


def split(run: Path) -> dict[str, float]:
    """Minutes spent collecting, updating and evaluating in ``run``."""
    with open(run / "log.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return {part: round(sum(float(r[f"time/{part}_s"] or 0) for r in rows) / 60, 1) for part in ("collect", "update", "eval")}


def plot(runs: dict[str, Path], finals: dict[str, Path], out_png: Path) -> Path:
    from hgar_policy.evaluation.evaluate import wilson
    from hgar_policy.evaluation.report import figure

    with figure(out_png, size=(10, 3.6), grid=(1, 2)) as (_, grid):
        axes = grid[0]
        for name, run in runs.items():
            points = evaluations(run)
            for ax, x in zip(axes, (0, 1)):
                xs = [p[x] for p in points]
                ys = [p[2] for p in points]
                lo, hi = zip(*(wilson(round(p[2] * p[3]), p[3]) for p in points))
                line, = ax.plot(xs, ys, "o-", label=f"{name} (in-run, {points[0][3]} seeds from 100000)")
                ax.fill_between(xs, lo, hi, color=line.get_color(), alpha=0.15)
                if name in finals:
                    res = json.loads((finals[name] / "results.json").read_text())["metrics"]
                    n = res["episodes"]
                    k = round(res["success_rate"] * n)
                    lo1, hi1 = wilson(k, n)
                    ax.errorbar([end(run)[x]], [k / n], yerr=[[k / n - lo1], [hi1 - k / n]], fmt="s", color=line.get_color(),
                                capsize=3, label=f"{name}, hgar eval on {n} other seeds")
        axes[0].set_xlabel("wall-clock minutes (2-core CPU)")
        axes[1].set_xlabel("env steps (thousands)")
        axes[1].xaxis.set_major_formatter(lambda v, _: f"{v / 1000:g}")
        for ax in axes:
            ax.set_ylabel("success rate")
            ax.set_ylim(0, 1)
        axes[1].legend(fontsize=6)
    return out_png


def named(pairs: list[str]) -> dict[str, Path]:
    out = {}
    for pair in pairs:
        name, _, path = pair.partition("=")
        if not path:
            raise SystemExit(f"give NAME=DIR, got {pair!r}")
        out[name] = Path(path)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", action="append", required=True, help="NAME=DIR of an hgar finetune run")
    parser.add_argument("--final", action="append", default=[], help="NAME=DIR of an hgar eval of that run's policy")
    parser.add_argument("--out", default="finetune_methods.png")
    args = parser.parse_args(argv)
    runs, finals = named(args.run), named(args.final)
    for name, run in runs.items():
        print(f"{name}: minutes collecting, updating, evaluating: {split(run)}")
    print(f"wrote {plot(runs, finals, Path(args.out))}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
