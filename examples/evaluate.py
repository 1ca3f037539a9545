"""Evaluate a policy in closed loop from Python: the function behind ``hgar eval``.

    python examples/evaluate.py runs/pretrain/pusht_lowdim_tiny/checkpoint [--episodes 50]
    python examples/evaluate.py expert --task pusht-m

Seeds 100000, 100001, ... (disjoint from the demonstrations' 0, 1, ...), 300 steps at most. Prints the
binary success rate (with its 95 % interval) and the PushT score (mean per-episode best
clip(coverage / 0.95)) apart, and writes the report to runs/eval/example/.
"""

import argparse

from hgar_policy.evaluation.evaluate import evaluate
from hgar_policy.evaluation.report import summary_line


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("policy", help="an H-GAR checkpoint directory, 'expert' or 'random'")
    parser.add_argument("--task", help="default: the checkpoint's")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--max-steps", type=int)
    parser.add_argument("--out", default="runs/eval/example")
    args = parser.parse_args(argv)
    results = evaluate(args.policy, args.task, args.episodes, num_envs=2, out=args.out, max_episode_steps=args.max_steps)
    print(summary_line(results))
    print(f"report: {args.out}/summary.md")


if __name__ == "__main__":
    main()
