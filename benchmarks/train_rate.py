"""Training rate, H-GAR's tiny preset against LeRobot's Diffusion Policy, on the same demonstrations, in one run.

    python benchmarks/train_rate.py --data runs/demos/pusht1000.zarr [--steps 300] [--match-steps 6600]

Run it in LeRobot's venv (docs/datasets.md, LeRobot). It trains each for ``--steps`` steps at batch 64 on the CPU:
``hgar pretrain`` (low-dim, float32, as ``hgar study`` trains its rows) and ``lerobot-train`` with the size
``hgar study`` gives its Diffusion Policy row (a (64, 128, 256) U-Net, 10 inference steps), on the same
demonstrations exported to LeRobot's format (low-dim: agent and block state). Each rate leaves out the
first third of the steps (start-up, first allocations): H-GAR's from its log's clock, LeRobot's from its
own per-step timers (``updt_s``, the update, and ``data_s``, its data loading). It prints both rates,
their ratio, LeRobot's data-loading share, and how many Diffusion Policy steps take the wall time of
``--match-steps`` H-GAR steps: the ``--lerobot-steps`` that gives both rows of ``hgar study table1`` the
same budget.
"""

import argparse
import csv
import re
import tempfile
from pathlib import Path


def hgar_rate(data: str, task: str, steps: int, out: Path) -> float:
    """Steps/s of ``hgar pretrain`` (low-dim, float32) from its log's clock, between the first row at a third of
    ``steps`` or later and the last row before the end (whose clock includes the run's one validation)."""
    from hgar_policy.train import TrainArgs, train

    train(TrainArgs(task=task, data=data, out=str(out), obs_mode="lowdim", steps=steps, val_every=steps,
                    log_every=max(1, steps // 12), amp=False, progress=False))
    clock = {int(r["step"]): float(r["time/elapsed_s"]) for r in csv.DictReader(open(out / "log.csv"))}
    first, last = min(s for s in clock if s >= steps // 3), max(s for s in clock if s < steps)
    return (last - first) / (clock[last] - clock[first])


def lerobot_rate(data: Path, steps: int, out: Path, workers: int = 0) -> tuple[float, float]:
    """Steps/s of ``lerobot-train`` with ``workers`` data-loading processes over the log intervals after the
    first, and the share of each step spent waiting for data."""
    from hgar_app.budgets import STUDY_BUDGETS
    from hgar_app.lerobot_run import lerobot_train

    log = out.with_name("lerobot-train.log")
    try:
        lerobot_train(data, out, steps, STUDY_BUDGETS["default"].lerobot, log, log_freq=max(1, steps // 3),
                      workers=workers)
    except ValueError as err:  # the log lies in a temporary directory that is about to go: show its end
        raise SystemExit(f"{err.args[0].split(';')[0]}; the end of its output:\n{log.read_text()[-3000:]}") from None
    rows = [(float(re.search(r"updt_s:([\d.]+)", line)[1]), float(re.search(r"data_s:([\d.]+)", line)[1]))
            for line in log.read_text().splitlines() if "updt_s:" in line and "data_s:" in line]
    if len(rows) < 2:
        raise SystemExit(f"lerobot-train logged {len(rows)} timing line(s) (updt_s, data_s) in {log}: give more --steps")
    update, loading = (sum(x) / (len(rows) - 1) for x in zip(*rows[1:]))
    return 1 / (update + loading), loading / (update + loading)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", required=True, help="demonstrations written by hgar collect (a .zarr)")
    parser.add_argument("--steps", type=int, default=300, help="training steps for each (at least 12)")
    parser.add_argument("--match-steps", type=int, default=6600,
                        help="H-GAR steps whose wall time the Diffusion Policy steps should match (hgar study's budget)")
    parser.add_argument("--lerobot-workers", type=int, nargs="+", default=[0],
                        help="lerobot-train's data-loading processes (--num_workers), one measurement each (hgar study "
                             "--lerobot-workers)")
    parser.add_argument("--lerobot-data", default=None,
                        help="an export of --data made before (hgar export --format lerobot --no-images --env-state)")
    args = parser.parse_args()
    if args.steps < 12:
        parser.error(f"--steps must be at least 12, got {args.steps}")
    if min(args.lerobot_workers) < 0:
        parser.error(f"--lerobot-workers must be 0 or more, got {' '.join(map(str, args.lerobot_workers))}")
    from hgar_env.data import dataset
    from hgar_env.data.export import ExportArgs
    from hgar_env.data.lerobot_format import export_lerobot

    try:
        task = dataset.open_arrays(args.data)[0]["task"]  # the attributes only: nothing is read yet
    except (OSError, ValueError) as err:
        parser.error(f"--data {args.data}: {err}")
    with tempfile.TemporaryDirectory(prefix="train-rate-") as tmp:
        tmp = Path(tmp)
        hgar = hgar_rate(args.data, task, args.steps, tmp / "hgar")
        demos = Path(args.lerobot_data) if args.lerobot_data else tmp / "demos"
        if not args.lerobot_data:
            export_lerobot(ExportArgs(data=args.data, format="lerobot", out=str(demos), images=False, env_state=True,
                                      progress=False))
        rates = {w: lerobot_rate(demos, args.steps, tmp / f"lerobot-{w}", w) for w in args.lerobot_workers}
    print(f"{task}, batch 64, {args.steps} steps each, the CPU:")
    print(f"  H-GAR tiny (low-dim, float32)          {hgar:.3f} steps/s")
    for workers, (dp, loading) in rates.items():
        print(f"  LeRobot Diffusion Policy (64-128-256)  {dp:.3f} steps/s ({loading:.0%} of each step loading data), "
              f"{workers} workers")
    workers, (dp, _) = max(rates.items(), key=lambda kv: kv[1][0])
    print(f"  ratio H-GAR / Diffusion Policy         {hgar / dp:.2f}x ({workers} workers)")
    print(f"  Diffusion Policy steps in the time of {args.match_steps} H-GAR steps: {round(dp * args.match_steps / hgar, -2):.0f}")


if __name__ == "__main__":
    main()
