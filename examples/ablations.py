"""The paper's ablations (Tables 4 to 6) on the tiny preset: pretrain each, evaluate each, compare.

    python examples/ablations.py --ablations full gos-only iaar-no-bank --steps 3000

Each ablation is also one command of its own:

    hgar pretrain --task pusht --data runs/demos/pusht.zarr --ablation bank-fifo --out runs/ablations/pusht/bank-fifo
    hgar eval --policy runs/ablations/pusht/bank-fifo/checkpoint

Names: see ``hgar_policy.config.ABLATIONS``. Demonstrations are collected first if ``--data`` is missing.
A run interrupted (Ctrl-C) resumes from its checkpoint; one already trained to --steps is only evaluated again.
"""

import argparse
from pathlib import Path

from hgar_env.data.collect import collect
from hgar_policy.config import ABLATIONS
from hgar_policy.evaluation.evaluate import evaluate
from hgar_policy.evaluation.report import compare, summary_line
from hgar_policy.train import TrainArgs, train


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="pusht")
    p.add_argument("--ablations", nargs="+", default=["full", "no-gos-no-iaar", "iaar-no-bank"], choices=list(ABLATIONS))
    p.add_argument("--data", help="demonstrations (default runs/demos/<task>.zarr, collected if missing)")
    p.add_argument("--demos", type=int, default=200, help="episodes to collect when --data is missing")
    p.add_argument("--obs-mode", default="lowdim", choices=("lowdim", "pixels"))
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--num-envs", type=int, default=2)
    p.add_argument("--max-steps", type=int, help="episode step limit in evaluation (default: the env's)")
    p.add_argument("--out", default="runs/ablations")
    args = p.parse_args(argv)

    data = Path(args.data or f"runs/demos/{args.task}.zarr")
    if not data.exists():
        collect(args.task, args.demos, data)
    root = Path(args.out) / args.task
    runs = []
    for name in args.ablations:
        run = root / name
        resume = (run / "checkpoint" / "train_state.pt").exists()  # a run trained to --steps resumes with nothing to do
        # bank_dropout 0: the paper's training, which its ablations compare
        train(TrainArgs(task=args.task, data=str(data), out=str(run), ablation=name, obs_mode=args.obs_mode, bank_dropout=0.0,
                        steps=args.steps, val_every=max(1, args.steps // 4), resume=resume, overwrite=not resume))
        results = evaluate(run / "checkpoint", args.task, args.episodes, num_envs=args.num_envs, out=run / "eval",
                           videos=1, max_episode_steps=args.max_steps)
        print(f"{name}: {summary_line(results)}")
        runs.append(run / "eval")
    out = compare(runs, root / "compare", labels=args.ablations)
    print((out / "compare.md").read_text())


if __name__ == "__main__":
    main()
