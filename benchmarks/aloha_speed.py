"""Env steps/s of the ALOHA tasks against gym-aloha's TransferCube, measured in the same run; prints ratios.

    python benchmarks/aloha_speed.py [--repeats 3]

gym-aloha runs from its own venv (benchmarks/.venv-gym-aloha, created on first use: it pins
mujoco < 3.9 and dm_control). Each row alternates ours and the peer ``--repeats`` times, each in a
fresh process, and reports medians: ``default`` is each env at its defaults (ours renders both 96 x 96
cameras every step; gym-aloha renders its 480 x 640 top camera), ``physics`` leaves the cameras out.
Both drive the arm by a random walk that stays clear of the objects; last, ``handled`` (ours only)
replays the scripted experts' episodes without cameras, so the objects are being moved.
"""

import argparse
import json
import statistics
import subprocess
import sys

from _peer import GYM_ALOHA, HERE, peer_python

OURS = ("HGAR-AlohaPlacement-v0", "HGAR-AlohaDrawer-v0", "HGAR-AlohaMouse-v0", "HGAR-AlohaTowel-v0")
PEER = "gym_aloha/AlohaTransferCube-v0"
STEPS = {"default": 1500, "physics": 4000}
PEER_STEPS = {"default": 100, "physics": 4000}


def run(python, env_id, mode, steps):
    out = subprocess.run([python, HERE / "aloha_speed_worker.py", env_id, mode, str(steps)],
                         check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])["steps_per_s"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    peer = peer_python("gym-aloha", GYM_ALOHA)
    print(f"{'env':<26}{'mode':<9}{'hgar steps/s':>13}{'gym-aloha steps/s':>19}{'ratio':>8}")
    for mode in ("default", "physics"):
        theirs = []
        ours = {env_id: [] for env_id in OURS}
        for _ in range(args.repeats):
            theirs.append(run(peer, PEER, mode, PEER_STEPS[mode]))
            for env_id in OURS:
                ours[env_id].append(run(sys.executable, env_id, mode, STEPS[mode]))
        b = statistics.median(theirs)
        for env_id, values in ours.items():
            a = statistics.median(values)
            print(f"{env_id:<26}{mode:<9}{a:>13,.0f}{b:>19,.1f}{a / b:>7.1f}x", flush=True)
    for env_id in OURS:
        a = statistics.median(run(sys.executable, env_id, "handled", STEPS["physics"]) for _ in range(args.repeats))
        print(f"{env_id:<26}{'handled':<9}{a:>13,.0f}{'-':>19}", flush=True)


if __name__ == "__main__":
    main()
