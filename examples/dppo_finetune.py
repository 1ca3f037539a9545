"""RL fine-tuning of a pretrained H-GAR checkpoint's refiner (DPPO), then evaluation before and after.

    python examples/dppo_finetune.py runs/pretrain/pusht-lowdim/checkpoint --iterations 20

The same as ``hgar finetune`` plus ``hgar eval`` of both checkpoints on the same 50 seeds.
"""

import argparse

from finetune.train import FinetuneArgs, train
from hgar_policy.evaluation.evaluate import evaluate
from hgar_policy.evaluation.report import summary_line


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint")
    p.add_argument("--iterations", type=int, default=20)
    p.add_argument("--frames-per-batch", type=int, default=256)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--max-steps", type=int, help="episode step limit (default: the env's)")
    p.add_argument("--out", default="runs/finetune/example")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier run of this example in --out")
    args = p.parse_args(argv)
    kw = dict(videos=0, max_episode_steps=args.max_steps, num_envs=2)
    before = evaluate(args.checkpoint, episodes=args.episodes, out=f"{args.out}/eval_before", **kw)
    try:
        train(FinetuneArgs(algo="dppo", checkpoint=args.checkpoint, out=args.out, iterations=args.iterations, overwrite=args.overwrite,
                           frames_per_batch=args.frames_per_batch, eval_every=0, max_episode_steps=args.max_steps))
    except ValueError as err:  # e.g. --out already holds a run
        raise SystemExit(f"dppo_finetune.py: {err}") from None
    after = evaluate(f"{args.out}/checkpoint", episodes=args.episodes, out=f"{args.out}/eval_after", **kw)
    print(f"before: {summary_line(before)}\nafter:  {summary_line(after)}")


if __name__ == "__main__":
    main()
