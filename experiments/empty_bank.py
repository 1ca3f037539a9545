"""Evaluate an H-GAR checkpoint twice on the same seeds: with its memory bank, and with the bank kept empty.

    python experiments/empty_bank.py results/study/paper-pusht-m/h-gar/pretrain/checkpoint --episodes 100
    python experiments/empty_bank.py runs/pretrain/aloha_drawer_lowdim/checkpoint --episodes 50

The copycat probe. In pretraining the bank holds the demonstrator's own past actions, which predict its
next ones well; a policy may learn to continue that history rather than read the observation, and then,
in closed loop, to continue its own mistakes (a stall goes on stalling). Kept empty, the bank is what
every training window at an episode's start saw, so the policy is still in its training distribution.
Prints both evaluations and the seed-by-seed difference (empty minus as trained) of success, the score
where the task has one and each stage where it has stages, with 95 % bootstrap intervals; nothing is written.

A diagnostic of past runs, not a use of the library; it made docs/policy.md, the copycat probe (the bank
kept empty against the bank as trained).
"""

import argparse

from hgar_app.study import bootstrap_ci
from hgar_policy import executor
from hgar_policy.evaluation.evaluate import evaluate
from hgar_policy.evaluation.report import summary_line
from hgar_policy.memory import MemoryBank
from hgar_policy.policy import HGARPolicy


class EmptyBank(MemoryBank):
    """A bank that takes no entries: every chunk is predicted as at an episode's start."""

    def insert(self, x, valid=None) -> None:
        pass


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="an H-GAR checkpoint directory whose config uses the bank")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed-start", type=int, default=100000)
    parser.add_argument("--num-envs", type=int, default=2)
    parser.add_argument("--max-steps", type=int, help="episode step limit (default: the env's)")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error("--episodes must be at least 1")
    try:
        policy = HGARPolicy.from_pretrained(args.checkpoint)
    except (FileNotFoundError, ValueError) as err:  # a bad checkpoint path or a damaged checkpoint
        parser.error(str(err))
    if not (policy.cfg.use_iaar and policy.cfg.use_bank):
        parser.error(f"{args.checkpoint} has no memory bank (use_iaar {policy.cfg.use_iaar}, use_bank {policy.cfg.use_bank})")
    kw = dict(episodes=args.episodes, seed_start=args.seed_start, num_envs=args.num_envs, videos=0, progress=False,
              max_episode_steps=args.max_steps)
    trained = evaluate(policy, **kw)
    print("with the bank:     ", summary_line(trained))
    executor.MemoryBank = EmptyBank  # the policy's closed loop builds its banks from this name when it resets
    try:
        policy.reset(args.num_envs)
        empty = evaluate(policy, **kw)
        if not isinstance(policy.loop.bank, EmptyBank):
            raise RuntimeError("the closed loop no longer builds its bank from hgar_policy.executor.MemoryBank: update this probe")
    finally:
        executor.MemoryBank = MemoryBank
    print("bank kept empty:   ", summary_line(empty))
    before = {e["seed"]: e for e in trained["episodes"]}
    first = trained["episodes"][0]
    figures = {"success": lambda e: e["success"]}
    if first["score"] is not None:
        figures["score"] = lambda e: e["score"]
    for stage in first["stages"]:  # ALOHA: each stage's completion
        figures[stage] = lambda e, stage=stage: e["stages"][stage]
    for name, value in figures.items():
        diff = [float(value(e)) - float(value(before[e["seed"]])) for e in empty["episodes"]]
        lo, hi = bootstrap_ci(diff)
        print(f"{name}, empty minus as trained, seed by seed: {sum(diff) / len(diff):+.3f} (95 % CI {lo:+.3f} to {hi:+.3f})")


if __name__ == "__main__":
    main()
