"""Env steps/s of HGAR-PushT-v0 against gym-pusht 0.1.8, measured in the same run; prints the ratios.

    python benchmarks/pusht_speed.py [--repeats 5]

gym-pusht runs from its own venv (benchmarks/.venv-gym-pusht, created on first use: it pins
pymunk < 7). Each configuration alternates the two implementations ``--repeats`` times, each in a fresh
process, and reports medians. Configurations: state and 96 x 96 pixel observations, uniform random
actions; a single env, and 2 worker processes: ours through ``gym.make_vec``'s default for our ids
(hgar_env.vector.ProcessVectorEnv), and both through Gymnasium's AsyncVectorEnv (gym-pusht has no vector
env of its own, so its row is the same in both). Last, the ceiling of the AsyncVectorEnv rows: a
do-nothing env with our spaces and info keys through it.
"""

import argparse
import json
import statistics
import subprocess
import sys

from _peer import GYM_PUSHT, HERE, peer_python

# (obs type, num envs, steps, our vectorization); gym-pusht's vector rows are always AsyncVectorEnv.
CONFIGS = [("state", 0, 20000, None), ("pixels", 0, 4000, None), ("state", 2, 20000, "default"),
           ("pixels", 2, 6000, "default"), ("state", 2, 10000, "async"), ("pixels", 2, 3000, "async")]
PEER_STEPS_SCALE = 0.1  # the peer is ~10x slower: fewer steps keep its runs as long as ours


def run(python, env_id, obs_type, num_envs, steps, vectorization="async"):
    out = subprocess.run(
        [python, HERE / "speed_worker.py", env_id, obs_type, str(num_envs), str(steps), vectorization],
        check=True, capture_output=True, text=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])["steps_per_s"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    peer = peer_python("gym-pusht", GYM_PUSHT)
    print(f"{'obs':<8}{'envs':>5}  {'hgar vectorization':<22}{'hgar steps/s':>13}{'gym-pusht steps/s':>19}{'ratio':>8}")
    for obs_type, num_envs, steps, vectorization in CONFIGS:
        ours, theirs = [], []
        for _ in range(args.repeats):
            ours.append(run(sys.executable, "HGAR-PushT-v0", obs_type, num_envs, steps, vectorization or "async"))
            theirs.append(run(peer, "gym_pusht/PushT-v0", obs_type, num_envs, int(steps * PEER_STEPS_SCALE)))
        a, b = statistics.median(ours), statistics.median(theirs)
        how = {None: "single env", "default": "ProcessVectorEnv", "async": "AsyncVectorEnv"}[vectorization]
        print(f"{obs_type:<8}{max(num_envs, 1):>5}  {how:<22}{a:>13,.0f}{b:>19,.0f}{a / b:>7.1f}x", flush=True)
    # The ceiling of the vector rows: a do-nothing env with our spaces and info keys, same messaging.
    for obs_type in ("state", "pixels"):
        null = statistics.median(run(sys.executable, "NullPushT-v0", obs_type, 2, 10000) for _ in range(3))
        print(f"AsyncVectorEnv, 2 workers, do-nothing env with our {obs_type} spaces and info: {null:,.0f} steps/s")


if __name__ == "__main__":
    main()
