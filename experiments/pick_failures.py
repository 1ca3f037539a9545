"""Where an ALOHA policy's pick-and-place stage fails: it never reaches the object, reaches it and never
lifts it, lifts it and lets it fall outside the target, or finishes the stage.

    python experiments/pick_failures.py runs/pretrain/aloha_drawer_lowdim/checkpoint --episodes 20
    python experiments/pick_failures.py expert --task aloha-drawer --episodes 5   # the expert: all placed

Each episode runs to the env's limit with the policy's deterministic chain; the object and the stage are
the task's pick (drawer: the toy into the drawer; placement: the cube into the plate and the toy into the
bowl; mouse: the mouse onto its pad). "Reached" means the grip site came within ``--reach`` of the
object's centre, "lifted" that the object rose ``--lift`` above where it lay at the start.

Where the arm aims: per object, the grip's lowest point before the object was lifted (where it went down
to grasp) against where the object lay, over the episodes, fitted per axis as ``aim = a + b * object``.
A policy that goes where the object is has b and R² near 1; one that reaches for the same place whatever
the frame shows, b near 0. With the median horizontal miss of that point from the object.
``--seed-start 0`` plays the demonstrations' own seeds: a failure there is one of fitting, not of
generalisation. ``--freeze-frames`` shows a pixel policy each episode's first frames throughout, beside
its true joints: what it does when the frames no longer show its own arm moving.

A diagnostic of past runs, not a use of the library; it made docs/results.md, "ALOHA policies" (where the
pixel mouse and placement fail).
"""

import argparse
from collections import Counter

import gymnasium as gym
import numpy as np

import hgar_env
from hgar_policy.policy import HGARPolicy

PICKS = {  # env id -> [(object, the stage it is placed for)], in the task's order
    "HGAR-AlohaDrawer-v0": [("toy", "toy_in_drawer")],
    "HGAR-AlohaPlacement-v0": [("cube", "cube_in_plate"), ("toy", "toy_in_bowl")],
    "HGAR-AlohaMouse-v0": [("mouse", "mouse_on_pad")],
}
OUTCOMES = ("never reached", "reached, not lifted", "lifted, not placed", "placed")


class PolicyActor:
    """The policy; with ``freeze_frames`` a pixel policy sees each episode's first camera frames throughout
    (the arm at home, the objects where they lay) beside its true joints."""

    def __init__(self, policy: HGARPolicy, freeze_frames: bool = False):
        self.policy, self.freeze_frames, self.first = policy, freeze_frames, None

    def start(self, seed: int) -> None:
        self.policy.reset(1)
        self.policy.seed_env(0, seed)

    def __call__(self, obs, info, first: bool) -> np.ndarray:
        if self.freeze_frames:
            if first:
                self.first = {k: v.copy() for k, v in obs.items() if k != "agent_pos"}
            obs = {**obs, **self.first}
        return self.policy.select_action(obs, episode_start=first)


class ExpertActor:
    def __init__(self, task: str):
        self.expert = hgar_env.make_expert(task)

    def start(self, seed: int) -> None:
        self.expert.reset()

    def __call__(self, obs, info, first: bool) -> np.ndarray:
        return self.expert.act(info)


def play(actor, env: gym.Env, seed: int, reach: float, lift: float) -> dict:
    """One episode -> {stage: (outcome, first step it was reached or None)} and the stage steps."""
    picks = PICKS[env.spec.id]
    obs, info = env.reset(seed=seed)
    actor.start(seed)
    sim = env.unwrapped
    start_pos = {obj: sim.data.body(obj).xpos.copy() for obj, _ in picks}
    rest = {obj: p[2] for obj, p in start_pos.items()}
    lowest = {obj: None for obj, _ in picks}  # the grip's lowest point while the object lay unlifted
    reached, lifted, stage_steps = {}, set(), {}
    step, start, done = 0, True, False
    while not done:
        obs, _, terminated, truncated, info = env.step(actor(obs, info, start))
        start, step, done = False, step + 1, terminated or truncated
        grip = sim.data.site("grip").xpos
        for obj, stage in picks:
            p = sim.data.body(obj).xpos
            if obj not in reached and np.linalg.norm(grip - p) < reach:
                reached[obj] = step
            if p[2] > rest[obj] + lift:
                lifted.add(obj)
            if obj not in lifted and (lowest[obj] is None or grip[2] < lowest[obj][2]):
                lowest[obj] = grip.copy()
        for name, ok in info["stages"].items():
            if ok and name not in stage_steps:
                stage_steps[name] = step
    result = {}
    for obj, stage in picks:
        if info["stages"][stage] or stage in stage_steps:
            outcome = OUTCOMES[3]
        elif obj in lifted:
            outcome = OUTCOMES[2]
        elif obj in reached:
            outcome = OUTCOMES[1]
        else:
            outcome = OUTCOMES[0]
        result[stage] = (outcome, reached.get(obj))
    aim = {obj: (start_pos[obj][:2], lowest[obj][:2]) for obj, _ in picks if lowest[obj] is not None}
    return {"picks": result, "stage_steps": stage_steps, "length": step, "aim": aim}


def aim_fit(pairs: list[tuple[np.ndarray, np.ndarray]]) -> str:
    """Objects' (x, y) and the grip's aim points over episodes -> per axis slope and R² of aim on object,
    and the median horizontal miss, as one line."""
    obj, aim = (np.array(v) for v in zip(*pairs))
    parts = []
    for axis, name in enumerate("xy"):
        x, y = obj[:, axis], aim[:, axis]
        b = np.cov(x, y)[0, 1] / np.var(x, ddof=1) if np.var(x) > 0 else float("nan")
        r2 = np.corrcoef(x, y)[0, 1] ** 2 if np.var(x) > 0 and np.var(y) > 0 else float("nan")
        parts.append(f"{name}: slope {b:.2f}, R² {r2:.2f}")
    miss = np.median(np.linalg.norm(aim - obj, axis=1)) * 100
    return f"{'; '.join(parts)}; median miss {miss:.1f} cm"


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", help="an H-GAR checkpoint of an ALOHA drawer, placement or mouse task, or expert")
    parser.add_argument("--task", help="the task, for the expert (a checkpoint knows its own)")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed-start", type=int, default=100000)
    parser.add_argument("--reach", type=float, default=0.02, help="grip site to object centre, m")
    parser.add_argument("--lift", type=float, default=0.02, help="height above the object's start, m")
    parser.add_argument("--freeze-frames", action="store_true",
                        help="a pixel policy sees each episode's first frames throughout, beside its true joints")
    args = parser.parse_args()
    try:
        if args.checkpoint == "expert":
            if not args.task:
                parser.error("the expert needs --task")
            env_id, actor, kwargs = hgar_env.env_id(args.task), ExpertActor(args.task), {"obs_type": "state"}
        else:
            policy = HGARPolicy.from_pretrained(args.checkpoint)
            if args.freeze_frames and policy.cfg.obs_mode != "pixels":
                parser.error("--freeze-frames is for a pixel policy; this one reads its state vector")
            env_id, actor = policy.cfg.env_id, PolicyActor(policy, args.freeze_frames)
            kwargs = {"obs_type": policy.obs_type, **dict(policy.cfg.env_kwargs)}
    except (FileNotFoundError, ValueError) as err:  # a bad checkpoint path or task name
        parser.error(str(err))
    if env_id not in PICKS:
        parser.error(f"{env_id} has no pick to diagnose; this reads {', '.join(PICKS)}")
    if args.episodes < 1:
        parser.error("--episodes must be at least 1")
    env = gym.make(env_id, **kwargs)
    counts = {stage: Counter() for _, stage in PICKS[env_id]}
    aims = {obj: [] for obj, _ in PICKS[env_id]}
    try:
        for seed in range(args.seed_start, args.seed_start + args.episodes):
            ep = play(actor, env, seed, args.reach, args.lift)
            line = ", ".join(f"{stage}: {outcome}" + (f" (reached at step {at})" if at else "")
                             for stage, (outcome, at) in ep["picks"].items())
            steps = ", ".join(f"{k} {v}" for k, v in ep["stage_steps"].items()) or "none"
            print(f"seed {seed}: {line}; stages first done at: {steps}; {ep['length']} steps", flush=True)
            for stage, (outcome, _) in ep["picks"].items():
                counts[stage][outcome] += 1
            for obj, pair in ep["aim"].items():
                aims[obj].append(pair)
    finally:
        env.close()
    seeds = f"seeds {args.seed_start}-{args.seed_start + args.episodes - 1}"
    for stage, c in counts.items():
        print(f"{stage} ({seeds}): " + ", ".join(f"{o} {c[o]}" for o in OUTCOMES))
    for obj, pairs in aims.items():
        if len(pairs) >= 3:
            print(f"where the grip went down for the {obj}, against where it lay: {aim_fit(pairs)}")


if __name__ == "__main__":
    main()
