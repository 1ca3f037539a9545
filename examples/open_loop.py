"""Replay an ALOHA dataset's own observations through a policy and compare its actions with the demonstrator's.

    python examples/open_loop.py runs/pretrain/aloha_mouse_pixels/checkpoint runs/demos/aloha-mouse.zarr --episodes 0 5 199

The policy's ``select_action`` sees the demonstration's observation at every step (the stored camera frames
and joints for a pixel policy, the joints and object state for a low-dim one) and executes its chunks as in
closed loop; the printed figure is the mean absolute difference from the demonstrator's action (rad, and m
for the gripper) over each executed chunk. A policy that follows the demonstrations here and still fails
in closed loop fails from its own drift, not from fitting or from its observation path.
"""

import argparse

import numpy as np

from hgar_env.dataset import DatasetError, load
from hgar_policy.data import image_key
from hgar_policy.policy import HGARPolicy


def observation(policy: HGARPolicy, episode: dict, t: int):
    """Step ``t`` of an ALOHA episode as the env would have given it to ``policy``."""
    cfg = policy.cfg
    if cfg.obs_mode == "pixels":
        return {**{c: episode[image_key(c)][t] for c in cfg.cameras}, "agent_pos": episode["agent_pos"][t]}
    joints = cfg.agent_pos_dim
    return {"agent_pos": episode["state"][t, :joints], "environment_state": episode["state"][t, joints:]}


def replay(policy: HGARPolicy, episode: dict, steps: int, seed: int = 0) -> np.ndarray:
    """The mean absolute action difference per executed chunk over an episode's first ``steps`` steps, the
    policy's noise seeded with ``seed``."""
    policy.reset(1)
    policy.seed_env(0, seed)
    diffs = [np.abs(policy.select_action(observation(policy, episode, t), episode_start=t == 0).reshape(-1)
                    - episode["action"][t]).mean() for t in range(min(steps, len(episode["action"])))]
    k = policy.cfg.n_action_steps
    return np.array([np.mean(diffs[i:i + k]) for i in range(0, len(diffs), k)])


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", help="an H-GAR checkpoint of an ALOHA task")
    parser.add_argument("data", help="a dataset of that task (hgar collect)")
    parser.add_argument("--episodes", type=int, nargs="+", default=[0], help="episode indices in the dataset")
    parser.add_argument("--steps", type=int, default=120, help="steps replayed per episode from its start")
    args = parser.parse_args()
    try:
        policy = HGARPolicy.from_pretrained(args.checkpoint)
        demos = load(args.data)
    except (FileNotFoundError, ValueError, DatasetError) as err:
        parser.error(str(err))
    if demos.attrs.get("env_id") != policy.cfg.env_id or "agent_pos" not in demos.data:
        parser.error(f"{args.data} holds {demos.attrs.get('env_id')}; the policy is of {policy.cfg.env_id} "
                     "(this replays ALOHA datasets)")
    if args.steps < 1 or any(not 0 <= e < demos.n_episodes for e in args.episodes):
        parser.error(f"--steps must be at least 1 and --episodes lie in 0..{demos.n_episodes - 1}")
    for e in args.episodes:
        episode = demos.episode(e)
        per_chunk = replay(policy, episode, args.steps, seed=e)
        print(f"episode {e}: mean |action - demonstrator's| per chunk {[round(float(x), 4) for x in per_chunk]}; "
              f"over the {min(args.steps, len(episode['action']))} steps {per_chunk.mean():.4f}", flush=True)


if __name__ == "__main__":
    main()
