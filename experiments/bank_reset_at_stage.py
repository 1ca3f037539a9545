"""Is an ALOHA policy's failure in a later stage caused by its memory bank? Play each seed twice with the
policy's deterministic chain: as trained, and with the bank emptied once, at the step where a named stage
is first done; with ``--handover N``, a third time with the scripted expert acting for the first N steps
and the policy (freshly reset) from there.

    python experiments/bank_reset_at_stage.py runs/pretrain/aloha_placement_lowdim_400dart/checkpoint \
        --stage cube_in_plate --episodes 20 --handover 200
    python experiments/bank_reset_at_stage.py runs/pretrain/aloha_drawer_lowdim_400dart/checkpoint \
        --stage toy_in_drawer --episodes 20 --handover 330

A probe, not a policy: the stage flags are evaluation labels and never reach a policy in training or
evaluation. If emptying the bank when the earlier stage ends lets the policy finish the later one, the
bank's contents (the policy's own past chunks, where training showed the demonstrator's) are what stops
it; if only the expert's hand-over does, it is the state the policy's earlier stage leaves behind.
Prints each mode's final-stage count and the seed-by-seed difference against the policy as trained.

A diagnostic of past runs, not a use of the library; it made docs/results.md, "ALOHA policies" (the bank
emptied at a stage, the expert's handover).
"""

import argparse

import gymnasium as gym
import numpy as np

import hgar_env
from hgar_app.study import bootstrap_ci
from hgar_policy.policy import HGARPolicy


def play(policy: HGARPolicy, env: gym.Env, seed: int, stage: str | None, handover: int = 0,
         task: str | None = None) -> tuple[dict, int | None]:
    """One episode -> its final stages and the step at which the bank was emptied (None: never).
    ``stage``: empty the bank when it is first done; ``handover``: the expert acts for that many steps first."""
    expert = hgar_env.make_expert(task) if handover else None
    obs, info = env.reset(seed=seed)
    policy.reset(1)
    policy.seed_env(0, seed)
    emptied, step, done = None, 0, False
    while not done:
        if expert is not None and step < handover:
            action = expert.act(info)
        else:
            if stage is not None and emptied is None and info["stages"][stage]:
                policy.loop.bank.reset()  # this env's bank (the policy plays one env)
                policy.loop.executed[0] = []
                emptied = step
            action = policy.select_action(obs, episode_start=step == handover)
        obs, _, terminated, truncated, info = env.step(action)
        step, done = step + 1, terminated or truncated
    return dict(info["stages"]), emptied


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="an ALOHA H-GAR checkpoint directory whose config uses the bank")
    parser.add_argument("--stage", required=True, help="the stage at whose first completion the bank is emptied")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed-start", type=int, default=100000)
    parser.add_argument("--handover", type=int, default=0, help="also play with the expert acting for the first N steps")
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
    limit = {"max_episode_steps": args.max_steps} if args.max_steps else {}
    env = gym.make(policy.cfg.env_id, obs_type=policy.obs_type, **limit, **dict(policy.cfg.env_kwargs))
    stages = env.unwrapped.stage_names
    if args.stage not in stages:
        parser.error(f"{policy.cfg.env_id} has no stage {args.stage!r}; its stages: {', '.join(stages)}")
    task = next(name for name in hgar_env.TASKS if hgar_env.env_id(name) == policy.cfg.env_id)
    last = stages[-1]
    modes = {"as trained": {}, f"bank emptied at {args.stage}": {"stage": args.stage}}
    if args.handover:
        modes[f"expert for {args.handover} steps"] = {"stage": None, "handover": args.handover, "task": task}
    seeds = range(args.seed_start, args.seed_start + args.episodes)
    done = {name: np.array([play(policy, env, s, **{"stage": None, **kw})[0][last] for s in seeds], dtype=float)
            for name, kw in modes.items()}
    base = done["as trained"]
    print(f"{policy.cfg.env_id}, {args.episodes} seeds from {args.seed_start}, the last stage ({last}):")
    for name, d in done.items():
        line = f"  {name}: {int(d.sum())}/{len(d)}"
        if name != "as trained":
            lo, hi = bootstrap_ci(d - base)
            line += f"; minus as trained, seed by seed: {np.mean(d - base):+.2f} (95 % CI {lo:+.2f} to {hi:+.2f})"
        print(line)


if __name__ == "__main__":
    main()
