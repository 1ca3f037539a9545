"""Replay an ALOHA dataset's own observations through a policy and compare its actions with the demonstrator's.

    python experiments/open_loop.py runs/pretrain/aloha_mouse_pixels/checkpoint runs/demos/aloha-mouse.zarr --episodes 0 5 199
    python experiments/open_loop.py runs/pretrain/aloha_mouse_pixels/checkpoint runs/demos/aloha-mouse.zarr --episodes 0 1 2 --steps 300 --closed-loop

The policy's ``select_action`` sees the demonstration's observation at every step (the stored camera frames
and joints for a pixel policy, the joints and object state for a low-dim one) and executes its chunks as in
closed loop; the printed figure is the mean absolute difference from the demonstrator's action (rad, and m
for the gripper) over each executed chunk. A policy that follows the demonstrations here and still fails
in closed loop fails from its own drift, not from fitting or from its observation path.

``--closed-loop`` measures that drift: the policy acts in the env from the episode's own seed (the env
reproduces the demonstration's first observation exactly) and the printed figure is, per executed chunk,
the largest absolute difference between the arm's joints and the demonstrator's at the same step (rad,
and m for the gripper). Where it leaves the demonstration's path, and how far, tells a policy that drifts
away at once from one that follows and fails late.

``--twin`` runs both at once: the policy acts in the env as with ``--closed-loop`` while a copy of it,
seeded alike, is fed the demonstration's observations as in the replay. Per executed chunk it prints the
largest joint gap between the env and the demonstration, and the largest gap between the two copies'
actions. Their first chunks are the same (the same first observation and noise); after that, an action
gap far above the joint gap says the policy turns a small difference in what it sees into a different
motion, one that grows with it says the difference compounds.

A diagnostic of past runs, not a use of the library; it made docs/results.md, "ALOHA policies" (the pixel
mouse's open-loop error and drift).
"""

import argparse
import copy

import gymnasium as gym
import numpy as np

import hgar_env  # noqa: F401  (registers the envs)
from hgar_env.data.dataset import DatasetError, load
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


def drift(policy: HGARPolicy, episode: dict, env_seed: int, steps: int,
          seed: int = 0) -> tuple[np.ndarray, int | None, int]:
    """While the policy acts in the env from the episode's seed ``env_seed`` for up to ``steps`` steps: the
    largest |joint - the demonstrator's joint| per executed chunk (over the demonstration's steps), the step
    at which the policy succeeded (None: it did not) and the steps played (fewer than ``steps`` when the
    success or the env's limit ends the episode)."""
    env, obs = _first_observation(policy, episode, env_seed)
    try:
        policy.reset(1)
        policy.seed_env(0, seed)
        diffs, succeeded = [], None
        for t in range(steps):
            if t < len(episode["agent_pos"]):
                diffs.append(np.abs(obs["agent_pos"] - episode["agent_pos"][t]).max())
            played = t + 1
            obs, _, terminated, truncated, info = env.step(policy.select_action(obs, episode_start=t == 0).reshape(-1))
            if info.get("is_success"):
                succeeded = played
                break
            if terminated or truncated:
                break
    finally:
        env.close()
    k = policy.cfg.n_action_steps
    return np.array([np.max(diffs[i:i + k]) for i in range(0, len(diffs), k)]), succeeded, played


def _first_observation(policy: HGARPolicy, episode: dict, env_seed: int) -> tuple[gym.Env, dict]:
    """The env made for ``policy`` and reset at ``env_seed``, refused unless its first observation is the episode's."""
    env = gym.make(policy.cfg.env_id, obs_type=policy.obs_type, **policy.cfg.env_kwargs)
    obs, _ = env.reset(seed=env_seed)
    stored = observation(policy, episode, 0)
    if any(np.shape(obs[k]) != np.shape(v) or not np.allclose(obs[k], v, atol=1e-5) for k, v in stored.items()):
        env.close()
        raise ValueError(f"the env's first observation from seed {env_seed} is not the episode's: the dataset was "
                         "collected with other env settings, so its path cannot be compared")
    return env, obs


def twin(policy: HGARPolicy, episode: dict, env_seed: int, steps: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The policy acting in the env from ``env_seed`` beside a copy of it fed the episode's observations,
    both seeded with ``seed``, over the demonstration's first ``steps`` steps (or until the env's episode
    ends): per executed chunk, the largest |joint - the demonstrator's| and the largest |action - the
    copy's action|."""
    fed = copy.deepcopy(policy)
    env, obs = _first_observation(policy, episode, env_seed)
    try:
        for p in (policy, fed):
            p.reset(1)
            p.seed_env(0, seed)
        joint_gap, action_gap = [], []
        for t in range(min(steps, len(episode["agent_pos"]))):
            acted = policy.select_action(obs, episode_start=t == 0).reshape(-1)
            shown = fed.select_action(observation(fed, episode, t), episode_start=t == 0).reshape(-1)
            joint_gap.append(np.abs(obs["agent_pos"] - episode["agent_pos"][t]).max())
            action_gap.append(np.abs(acted - shown).max())
            obs, _, terminated, truncated, info = env.step(acted)
            if info.get("is_success") or terminated or truncated:
                break
    finally:
        env.close()
    k = policy.cfg.n_action_steps
    per_chunk = [(np.max(joint_gap[i:i + k]), np.max(action_gap[i:i + k])) for i in range(0, len(joint_gap), k)]
    return np.array([j for j, _ in per_chunk]), np.array([a for _, a in per_chunk])


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", help="an H-GAR checkpoint of an ALOHA task")
    parser.add_argument("data", help="a dataset of that task (hgar collect)")
    parser.add_argument("--episodes", type=int, nargs="+", default=[0], help="episode indices in the dataset")
    parser.add_argument("--steps", type=int, default=120,
                        help="steps replayed (with --closed-loop: played) per episode from its start")
    parser.add_argument("--closed-loop", action="store_true",
                        help="act in the env from each episode's seed; print the joints' drift from the demonstration")
    parser.add_argument("--twin", action="store_true",
                        help="act in the env beside a copy fed the demonstration; print the joint and action gaps")
    args = parser.parse_args()
    if args.closed_loop and args.twin:
        parser.error("--closed-loop and --twin are two modes: give one")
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
        if args.twin:
            env_seed = int(demos.meta["episode_seeds"][e])
            try:
                joints, actions = twin(policy, episode, env_seed, args.steps, seed=e)
            except ValueError as err:
                parser.error(f"episode {e}: {err}")
            print(f"episode {e} (seed {env_seed}), per chunk: max |joint - demonstrator's| "
                  f"{[round(float(x), 4) for x in joints]}; max |action - the fed copy's| "
                  f"{[round(float(x), 4) for x in actions]}", flush=True)
            continue
        if args.closed_loop:
            env_seed = int(demos.meta["episode_seeds"][e])
            try:
                per_chunk, succeeded, played = drift(policy, episode, env_seed, args.steps, seed=e)
            except ValueError as err:
                parser.error(f"episode {e}: {err}")
            outcome = f"succeeded at step {succeeded}" if succeeded else f"no success in {played} steps"
            print(f"episode {e} (seed {env_seed}), closed loop: max |joint - demonstrator's| per chunk "
                  f"{[round(float(x), 4) for x in per_chunk]}; largest {per_chunk.max():.4f}; {outcome} "
                  f"(the demonstration's {len(episode['action'])})", flush=True)
            continue
        per_chunk = replay(policy, episode, args.steps, seed=e)
        print(f"episode {e}: mean |action - demonstrator's| per chunk {[round(float(x), 4) for x in per_chunk]}; "
              f"over the {min(args.steps, len(episode['action']))} steps {per_chunk.mean():.4f}", flush=True)


if __name__ == "__main__":
    main()
