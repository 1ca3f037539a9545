"""Env steps/s of HGAR-PushT-v0 against gym-pusht 0.1.8, measured in the same run; prints the ratios.

    python benchmarks/pusht_speed.py [--repeats 5]

gym-pusht runs from its own venv (benchmarks/.venv-gym-pusht, created on first use: it pins
pymunk < 7). Each configuration alternates the two implementations ``--repeats`` times, each in a fresh
process, and reports medians. Configurations: state and 96 x 96 pixel observations, a single env and a
2-worker AsyncVectorEnv, uniform random actions. Last, the messaging ceiling of the vector rows: a
do-nothing env with our spaces and info keys through the same AsyncVectorEnv.
"""

import argparse
import json
import statistics
import subprocess
import sys

from _peer import GYM_PUSHT, HERE, peer_python

CONFIGS = [("state", 0, 20000), ("pixels", 0, 4000), ("state", 2, 10000), ("pixels", 2, 3000)]
PEER_STEPS_SCALE = 0.1  # the peer is ~10x slower: fewer steps keep its runs as long as ours


def run(python, env_id, obs_type, num_envs, steps):
    out = subprocess.run(
        [python, HERE / "speed_worker.py", env_id, obs_type, str(num_envs), str(steps)],
        check=True, capture_output=True, text=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])["steps_per_s"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    peer = peer_python("gym-pusht", GYM_PUSHT)
    print(f"{'obs':<8}{'envs':>5}{'hgar steps/s':>15}{'gym-pusht steps/s':>20}{'ratio':>8}")
    for obs_type, num_envs, steps in CONFIGS:
        ours, theirs = [], []
        for _ in range(args.repeats):
            ours.append(run(sys.executable, "HGAR-PushT-v0", obs_type, num_envs, steps))
            theirs.append(run(peer, "gym_pusht/PushT-v0", obs_type, num_envs, int(steps * PEER_STEPS_SCALE)))
        a, b = statistics.median(ours), statistics.median(theirs)
        print(f"{obs_type:<8}{max(num_envs, 1):>5}{a:>15,.0f}{b:>20,.0f}{a / b:>7.1f}x", flush=True)
    # The ceiling of the vector rows: a do-nothing env with our spaces and info keys, same messaging.
    for obs_type in ("state", "pixels"):
        null = statistics.median(run(sys.executable, "NullPushT-v0", obs_type, 2, 10000) for _ in range(3))
        print(f"AsyncVectorEnv, 2 workers, do-nothing env with our {obs_type} spaces and info: {null:,.0f} steps/s")


if __name__ == "__main__":
    main()
