"""Times one PushT implementation; runs in our venv or in gym-pusht's (see pusht_speed.py).

    python speed_worker.py ENV_ID OBS_TYPE NUM_ENVS STEPS [VECTORIZATION]

Prints steps/s as JSON. Actions: uniform random over the action space, from a fixed seed, the same
sequence for every implementation. Vector runs have one worker process per env: VECTORIZATION "async"
(default) is Gymnasium's AsyncVectorEnv, "default" the id's own ``gym.make_vec`` default (for hgar's ids
hgar_env.vector.ProcessVectorEnv).
"""

import json
import sys
import time

import gymnasium as gym
import numpy as np


class NullPushT(gym.Env):
    """Does nothing, with HGAR-PushT-v0's spaces and info keys: what vector-env messaging alone costs."""

    def __init__(self, obs_type="state"):
        import hgar_env  # noqa: F401

        self._like = gym.make("HGAR-PushT-v0", obs_type=obs_type)
        self.observation_space, self.action_space = self._like.observation_space, self._like.action_space
        self._obs, self._info = self._like.reset(seed=0)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return _fresh(self._obs), _fresh(self._info)

    def step(self, action):
        return _fresh(self._obs), 0.0, False, False, _fresh(self._info)


def _fresh(x):
    """New arrays, as a real env returns each step (cheaper than deepcopy, which would dominate)."""
    if isinstance(x, dict):
        return {k: _fresh(v) for k, v in x.items()}
    return x.copy() if isinstance(x, np.ndarray) else x


gym.register("NullPushT-v0", entry_point=NullPushT, max_episode_steps=300)


def main(env_id: str, obs_type: str, num_envs: int, steps: int, vectorization: str = "async") -> None:
    __import__("gym_pusht" if env_id.startswith("gym_pusht") else "hgar_env")
    actions = np.random.default_rng(0).uniform(0, 512, (steps, max(num_envs, 1), 2)).astype(np.float32)
    if num_envs == 0:  # a single env, no vector wrapper
        env = gym.make(env_id, obs_type=obs_type)
        env.reset(seed=0)
        start = time.perf_counter()
        for a in actions[:, 0]:
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()
        total = steps
    else:
        mode = None if vectorization == "default" else vectorization
        env = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode=mode, obs_type=obs_type)
        env.reset(seed=0)
        start = time.perf_counter()
        for a in actions:
            env.step(a)  # autoreset
        total = steps * num_envs
    elapsed = time.perf_counter() - start
    env.close()
    print(json.dumps({"steps_per_s": total / elapsed}))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), *sys.argv[5:])
