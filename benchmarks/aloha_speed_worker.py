"""Times one ALOHA env; runs in our venv or in gym-aloha's (see aloha_speed.py).

    python aloha_speed_worker.py ENV_ID MODE STEPS

MODE ``default``: env.step at the env's defaults (ours: 96 x 96 ``top`` and ``left_wrist`` images;
gym-aloha: its 480 x 640 ``top`` image). MODE ``physics``: no cameras (ours: ``obs_type="state"``, the
whole env step; gym-aloha: its task's action mapping and its MuJoCo physics stepped directly, 10 substeps per
control step, as its ``step`` does before rendering). Actions: a seeded random walk of joint targets around the start pose,
the same for every run. MODE ``handled`` (ours only): no cameras, the actions of the scripted expert's episodes
(seeds from 100000, recorded untimed, then replayed and timed), so the objects are being handled: STEPS bounds
the timed steps. Prints steps/s as JSON.
"""

import json
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import numpy as np


def walk(start: np.ndarray, steps: int, scale: float) -> np.ndarray:
    rng = np.random.default_rng(0)
    return (start + np.cumsum(rng.normal(0, scale, (steps, len(start))), axis=0) * 0.1).astype(np.float32)


def expert_episodes(env, env_id: str, steps: int) -> list:
    """(seed, actions) of whole expert episodes from seed 100000 on, about ``steps`` actions in all."""
    import hgar_env

    expert, episodes, total = hgar_env.make_expert(env_id), [], 0
    for seed in range(100000, 100100):
        _, info = env.reset(seed=seed)
        expert.reset()
        actions, done = [], False
        while not done:
            actions.append(expert.act(info))
            _, _, terminated, truncated, info = env.step(actions[-1])
            done = terminated or truncated
        episodes.append((seed, actions))
        total += len(actions)
        if total >= steps:
            return episodes
    return episodes


def main(env_id: str, mode: str, steps: int) -> None:
    if env_id.startswith("gym_aloha"):
        import gym_aloha  # noqa: F401

        env = gym.make(env_id)
        env.reset(seed=0)
        physics, task = env.unwrapped._env.physics, env.unwrapped._env.task
        start = np.array(physics.data.qpos[:14], dtype=np.float64)
        actions = np.clip(walk(start, steps, 0.02), -1, 1)  # its declared action space is Box(-1, 1)
        t0 = time.perf_counter()
        for a in actions:
            if mode == "physics":
                task.before_step(a, physics)  # its 14 targets -> 16 actuators (two per gripper)
                for _ in range(10):
                    physics.step()
            else:
                env.step(a)
    else:
        import hgar_env  # noqa: F401
        from hgar_env.aloha import scene

        env = gym.make(env_id, **({} if mode == "default" else {"obs_type": "state"}))
        if mode == "handled":
            episodes = expert_episodes(env, env_id, steps)
            t0 = time.perf_counter()
            for seed, actions in episodes:
                env.reset(seed=seed)
                for a in actions:
                    env.step(a)
            steps = sum(len(actions) for _, actions in episodes)
            elapsed = time.perf_counter() - t0
            env.close()
            print(json.dumps({"steps_per_s": steps / elapsed}))
            return
        env.reset(seed=0)
        low, high = env.action_space.low, env.action_space.high
        actions = np.clip(walk(scene.HOME, steps, 0.02), low, high)
        t0 = time.perf_counter()
        for a in actions:
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()
    elapsed = time.perf_counter() - t0
    env.close()
    print(json.dumps({"steps_per_s": steps / elapsed}))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]))
