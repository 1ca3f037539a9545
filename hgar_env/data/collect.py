"""``hgar collect``: record scripted-expert demonstrations into a dataset (see ``hgar_env.data.dataset``).

Episodes are first saved one file each in ``<out>.partial/`` (each written to a temporary name and
renamed), so Ctrl-C loses at most the episode being played and rerunning the same command resumes.
When enough episodes are in, they are written into ``<out>`` in one atomic rename.
"""

from __future__ import annotations

from typing import ClassVar

import json
import math
import shutil
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

import hgar_env
from hgar_env import pusht_geometry as geom
from hgar_env.data import dataset
from hgar_env.errors import UserError


def is_aloha(env_id: str) -> bool:
    return env_id in hgar_env.ALOHA_IDS


class ActionNoise:
    """DART's noise injection (Laskey et al., 2017): the env executes the expert's action plus noise, the
    dataset records the expert's own action, so the demonstrations visit states off the expert's path and
    label each with the expert's correction back to it (what a cloned policy's drift needs and clean
    demonstrations never show). The noise is Gaussian and correlated in time, an AR(1) process with
    stationary std ``scale`` of each dimension's action-space range and correlation time ``steps``
    control steps (i.i.d. noise on absolute targets is mostly filtered out by the controllers), drawn from
    the episode's seed; the noisy action is clipped to the action space."""

    def __init__(self, space: gym.spaces.Box, scale: float, steps: float, seed: int):
        self.low, self.high = space.low.astype(np.float64), space.high.astype(np.float64)
        self.std = scale * (self.high - self.low)
        self.rho = math.exp(-1.0 / steps)
        self.rng = np.random.default_rng([seed, 0xDA27])
        self.state = self.std * self.rng.standard_normal(self.std.shape)  # stationary from the first step

    def __call__(self, action: np.ndarray) -> np.ndarray:
        executed = np.clip(action + self.state, self.low, self.high).astype(np.asarray(action).dtype)
        self.state = self.rho * self.state + math.sqrt(1 - self.rho ** 2) * self.std * self.rng.standard_normal(self.std.shape)
        return executed


def episode_action_noise(attrs: dict, meta: dict) -> list[dict | None]:
    """Each episode's DART noise as ``collect`` drew it (``{"scale", "steps"}``, None for a clean
    episode): a collected dataset's own ``action_noise``, a pooled one's per source (``hgar merge``
    keeps each source's in ``sources`` and each episode's source in ``meta/episode_source``)."""
    n = len(meta["episode_seeds"])
    if "episode_source" in meta and "sources" in attrs:
        sources = [s.get("action_noise") for s in attrs["sources"]]
        return [sources[int(j)] for j in meta["episode_source"]]
    return [attrs.get("action_noise")] * n


def executed_actions(actions: np.ndarray, space: gym.spaces.Box, noise: dict | None, seed: int) -> np.ndarray:
    """The actions an episode's env executed when ``collect`` recorded it: its recorded ones (the
    expert's), perturbed by its DART ``noise`` drawn again from its ``seed`` (``ActionNoise``); a clean
    episode's as recorded."""
    if not noise:
        return actions
    perturb = ActionNoise(space, float(noise["scale"]), float(noise["steps"]), seed)
    return np.stack([perturb(a) for a in np.asarray(actions, dtype=np.float64)]).astype(actions.dtype)


def record_episode(env: gym.Env, expert, seed: int, noise: tuple[float, float] | None = None
                   ) -> tuple[dict[str, np.ndarray], dict]:
    """Play one expert episode; return per-step arrays and a summary (success, score, goal image).
    ``noise``: (scale, steps) of the ``ActionNoise`` the executed actions get; the recorded ones are the
    expert's."""
    perturb = ActionNoise(env.action_space, *noise, seed) if noise else (lambda a: a)
    if is_aloha(env.spec.id):
        return record_aloha_episode(env, expert, seed, perturb)
    obs, info = env.reset(seed=seed)
    instruction = info["instruction"]
    expert.reset()
    steps: dict[str, list] = {"img": [], "state": [], "keypoint": [], "action": [], "reward": []}
    has_goal = "goal_state" in obs
    if has_goal:
        steps["goal_state"] = []
    score, success = 0.0, False
    while True:
        action = expert.act(info)
        x, y, a = info["block_pose"]
        steps["img"].append(obs["pixels"])
        steps["state"].append([*info["agent_pos"], x, y, a % (2 * math.pi)])
        steps["keypoint"].append(geom.keypoints((x, y, a)))
        steps["action"].append(action)
        if has_goal:
            steps["goal_state"].append(obs["goal_state"])
        obs, reward, terminated, truncated, info = env.step(perturb(action))
        steps["reward"].append(reward)
        score, success = max(score, reward), success or info["is_success"]
        if terminated or truncated:
            break
    dtypes = {"img": np.uint8, "action": np.float32}
    arrays = {k: np.asarray(v, dtype=dtypes.get(k, np.float64)) for k, v in steps.items()}
    summary = {"seed": seed, "success": bool(success), "score": float(score), "length": len(arrays["action"]),
               "instruction": instruction}
    if has_goal:
        summary["goal_img"] = obs["goal_pixels"]
    return arrays, summary


def record_aloha_episode(env: gym.Env, expert, seed: int, perturb=lambda a: a) -> tuple[dict[str, np.ndarray], dict]:
    """An ALOHA task's episode: both cameras, joints, object state, the stage count; score = the share of
    stages done. ``perturb`` maps the expert's action to the executed one."""
    obs, info = env.reset(seed=seed)
    expert.reset()
    steps: dict[str, list] = {k: [] for k in ("img", "img_left_wrist", "agent_pos", "state", "action", "reward",
                                               "stage")}
    n_stages = len(info["stages"])
    while True:
        action = expert.act(info)
        steps["img"].append(obs["pixels_top"])
        steps["img_left_wrist"].append(obs["pixels_left_wrist"])
        steps["agent_pos"].append(obs["agent_pos"])
        steps["state"].append(np.concatenate([obs["agent_pos"], obs["environment_state"]]))
        steps["stage"].append(info["stage"])
        steps["action"].append(action)
        obs, reward, terminated, truncated, info = env.step(perturb(action))
        steps["reward"].append(reward)
        if terminated or truncated:
            break
    dtypes = {"img": np.uint8, "img_left_wrist": np.uint8, "action": np.float32, "agent_pos": np.float32,
              "state": np.float32, "stage": np.int64}
    arrays = {k: np.asarray(v, dtype=dtypes.get(k, np.float64)) for k, v in steps.items()}
    summary = {"seed": seed, "success": bool(info["is_success"]), "score": info["stage"] / n_stages,
               "length": len(arrays["action"]), "instruction": info["instruction"],
               "stages": {k: bool(v) for k, v in info["stages"].items()}}
    return arrays, summary


def _make_env(env_id: str, obs_size: int, randomize: bool) -> gym.Env:
    if is_aloha(env_id):
        return gym.make(env_id, environment_state=True, **hgar_env.image_kwargs(env_id, obs_size),
                        **({"randomize": True} if randomize else {}))
    if randomize:
        raise UserError(f"{env_id} has no randomisation option (--randomize: ALOHA placement and drawer)")
    return gym.make(env_id, obs_type="pixels_agent_pos", **hgar_env.image_kwargs(env_id, obs_size))


def _conventions(env, env_id: str) -> dict:
    if is_aloha(env_id):
        names = env.unwrapped.state_names
        return {"state_convention": "agent_pos (7: waist, shoulder, elbow, forearm_roll, wrist_angle, wrist_rotate "
                                    "rad, gripper m) then environment_state (" + ", ".join(names) + ")",
                "action_convention": "absolute joint targets (7), as agent_pos",
                "image_keys": {"img": "top", "img_left_wrist": "left_wrist"},
                "stage_names": list(env.unwrapped.stage_names)}
    return {"state_convention": "agent_x, agent_y, block_x, block_y, block_angle (px, rad), as obs_type='state'",
            "action_convention": "absolute agent target (x, y), px"}


def _save_atomic(path: Path, arrays: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)
    tmp.replace(path)


class Staging:
    """``<out>.partial/``: the episodes recorded so far, one ``.npz`` each, and the run's settings."""

    def __init__(self, out: Path, settings: dict):
        self.dir = out.with_name(out.name + ".partial")
        self.settings = settings
        settings_file = self.dir / "settings.json"
        if settings_file.exists():
            saved = json.loads(settings_file.read_text())
            if saved != settings:
                raise UserError(
                    f"{self.dir} holds an interrupted collection with other settings ({saved}); "
                    "rerun with those, or pass --overwrite to start again"
                )
        else:
            self.dir.mkdir(parents=True, exist_ok=True)
            tmp = settings_file.with_suffix(".tmp")
            tmp.write_text(json.dumps(settings, indent=1))
            tmp.replace(settings_file)

    def done(self) -> dict[int, dict]:
        """seed -> summary of every episode already played (kept or not)."""
        out = {}
        for f in sorted(self.dir.glob("seed_*.json")):
            summary = json.loads(f.read_text())
            out[summary["seed"]] = summary
        return out

    def add(self, arrays: dict | None, summary: dict) -> None:
        seed = summary["seed"]
        if arrays is not None:
            _save_atomic(self.dir / f"seed_{seed:08d}.npz", arrays)
        tmp = self.dir / f"seed_{seed:08d}.json.tmp"
        tmp.write_text(json.dumps(summary))
        tmp.replace(self.dir / f"seed_{seed:08d}.json")  # written last: marks the episode complete

    def load(self, seed: int) -> dict:
        try:
            with np.load(self.dir / f"seed_{seed:08d}.npz") as f:
                return dict(f)
        except Exception as err:
            raise dataset.DatasetError(f"{self.dir / f'seed_{seed:08d}.npz'}: unreadable ({err})") from err


def collect(task: str, episodes: int, out: Path, seed_start: int = 0, obs_size: int = 96,
            keep_failures: bool = False, overwrite: bool = False, progress: bool = True,
            randomize: bool = False, action_noise: float = 0.0, noise_steps: float = 10.0) -> dict:
    """Record ``episodes`` expert episodes of ``task`` into ``out``; returns the run's statistics.
    ``action_noise`` > 0 perturbs the executed actions (``ActionNoise``; the recorded ones stay the expert's).

    Raises ValueError for an existing ``out`` (without ``overwrite``) or an interrupted collection with
    other settings, and KeyboardInterrupt, naming what was kept, on Ctrl-C."""
    env_id = hgar_env.env_id(task)
    if episodes < 1:
        raise UserError(f"--episodes must be at least 1, got {episodes}")
    out = Path(out)
    if out.exists() and not overwrite:
        raise UserError(f"{out} exists; pass --overwrite to replace it, or another --out")
    if not (action_noise >= 0 and noise_steps > 0):
        raise UserError(f"--action-noise must be 0 or more and --noise-steps positive, got {action_noise} and {noise_steps}")
    noise = {"scale": action_noise, "steps": noise_steps} if action_noise else None
    settings = {"env_id": env_id, "seed_start": seed_start, "obs_size": obs_size, "keep_failures": keep_failures,
                "randomize": randomize, **({"action_noise": noise} if noise else {})}
    staging_dir = out.with_name(out.name + ".partial")
    if overwrite and staging_dir.exists():
        shutil.rmtree(staging_dir)
    staging = Staging(out, settings)
    env = _make_env(env_id, obs_size, randomize)
    expert = hgar_env.make_expert(env_id)
    start = time.perf_counter()
    done, kept = _play(env, expert, staging, episodes, seed_start, keep_failures, progress, task,
                       (action_noise, noise_steps) if noise else None)
    stats = _statistics([done[s] for s in sorted(done)], time.perf_counter() - start)
    expert_name = type(expert).__module__ + "." + type(expert).__qualname__
    _write(out, env, {"task": task, "obs_size": obs_size, "randomize": randomize, "expert": expert_name,
                      "action_noise": noise},
           staging, done, kept[:episodes], stats)
    shutil.rmtree(staging.dir)
    return stats


def _play(env, expert, staging: Staging, episodes: int, seed: int, keep_failures: bool, progress: bool,
          task: str, noise: tuple[float, float] | None = None) -> tuple[dict[int, dict], list[int]]:
    """Play expert episodes from ``seed`` on, skipping those already staged, until ``episodes`` are kept;
    returns every played episode's summary (seed -> summary) and the kept seeds."""
    from tqdm import tqdm

    done = staging.done()
    kept = sorted(s for s, summary in done.items() if summary["kept"])
    bar = tqdm(total=episodes, initial=min(len(kept), episodes), desc=f"collect {task}", unit="ep",
               disable=not progress, file=sys.stderr)
    try:
        while len(kept) < episodes:
            if seed not in done:
                arrays, summary = record_episode(env, expert, seed, noise)
                goal_img = summary.pop("goal_img", None)
                summary["kept"] = summary["success"] or keep_failures
                if summary["kept"] and goal_img is not None:
                    arrays["_goal_img"] = goal_img
                staging.add(arrays if summary["kept"] else None, summary)
                done[seed] = summary
                if summary["kept"]:
                    kept.append(seed)
                    bar.update(1)
                played = list(done.values())
                bar.set_postfix(success=f"{statistics.mean(s['success'] for s in played):.0%}",
                                steps=f"{statistics.median(s['length'] for s in played):.0f}")
            seed += 1
    except KeyboardInterrupt:
        raise KeyboardInterrupt(f"{len(kept)} episodes are kept in {staging.dir}") from None
    finally:
        bar.close()
    return done, kept


def _statistics(played: list[dict], seconds: float) -> dict:
    """The expert's figures over every episode played (kept or not)."""
    stats = {
        "episodes_played": len(played),
        "success_rate": statistics.mean(s["success"] for s in played),
        "mean_score": statistics.mean(s["score"] for s in played),
        "median_length": statistics.median(s["length"] for s in played),
        "collect_seconds": round(seconds, 1),
    }
    if "stages" in played[0]:
        stats["stage_rates"] = {k: statistics.mean(s["stages"][k] for s in played) for k in played[0]["stages"]}
    return stats


def _write(out: Path, env, run: dict, staging: Staging, done: dict, kept: list[int], stats: dict) -> None:
    """The kept episodes, their per-episode arrays and the dataset's attributes (``run``: task, obs_size,
    randomize, expert), as one dataset."""
    loaded = [staging.load(s) for s in kept]
    meta = {
        "episode_seeds": np.array(kept, dtype=np.int64),
        "episode_success": np.array([done[s]["success"] for s in kept]),
    }
    instructions = sorted({done[s]["instruction"] for s in kept})
    meta["episode_instruction"] = np.array([instructions.index(done[s]["instruction"]) for s in kept], dtype=np.int64)
    if "_goal_img" in loaded[0]:
        meta["episode_goal_img"] = np.stack([ep.pop("_goal_img") for ep in loaded])
    env_id = env.spec.id
    attrs = {
        "env_id": env_id,
        "env_version": env.spec.version,
        "task": run["task"],
        "obs_size": run["obs_size"],
        "randomize": run["randomize"],
        **({"action_noise": run["action_noise"]} if run.get("action_noise") else {}),
        **_conventions(env, env_id),
        "instructions": instructions,  # meta/episode_instruction indexes this list
        "expert": run["expert"],
        "expert_stats": stats,
        "hgar_version": _version(),
    }
    dataset.write(out, loaded, meta, attrs)


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("hgar")
    except PackageNotFoundError:
        return "unknown"


@dataclass
class CollectArgs:
    """``hgar collect``'s options."""

    # the options --help shows first; the others are under "advanced options"
    COMMON: ClassVar[tuple[str, ...]] = ("task", "episodes", "out", "seed_start", "obs_size", "overwrite")

    task: str = "pusht"
    """task name or env id: pusht, pusht-m, aloha-placement, aloha-drawer, aloha-mouse, aloha-towel"""
    episodes: int = 100
    """successful episodes to keep"""
    out: str | None = None
    """dataset path (default: runs/demos/<task>.zarr)"""
    seed_start: int = 0
    """seed of the first episode; then +1 each"""
    obs_size: int = 96
    """image width and height, px"""
    keep_failures: bool = False
    """keep the episodes the expert failed too"""
    randomize: bool = False
    """the augmented scenes (ALOHA placement and drawer: colours, sizes, toys, layouts)"""
    action_noise: float = 0.0
    """DART: executed actions get time-correlated noise of this std (a share of each action's range) while the expert's own are recorded; 0: clean"""
    noise_steps: float = 10.0
    """--action-noise's correlation time, control steps"""
    overwrite: bool = False
    """replace an existing dataset (it stays in place until the new one is complete)"""
    progress: bool = True
    """show a progress bar"""

    def __post_init__(self):
        hgar_env.env_id(self.task)  # UserError naming the valid tasks
        if self.episodes < 1:
            raise UserError(f"--episodes must be at least 1, got {self.episodes}")
        if self.obs_size < 8:
            raise UserError(f"--obs-size must be at least 8 px, got {self.obs_size}")
        if not (self.action_noise >= 0 and self.noise_steps > 0):  # also refuses NaN
            raise UserError(f"--action-noise must be 0 or more and --noise-steps positive, got {self.action_noise} "
                            f"and {self.noise_steps}")
        if self.out is None:
            self.out = str(Path("runs") / "demos" / f"{self.task}.zarr")


def cli(args: CollectArgs) -> int:
    """``hgar collect``: record, then report the expert's figures and the next command."""
    env_id = hgar_env.env_id(args.task)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        stats = collect(args.task, args.episodes, out, args.seed_start, args.obs_size, args.keep_failures,
                        args.overwrite, progress=args.progress, randomize=args.randomize,
                        action_noise=args.action_noise, noise_steps=args.noise_steps)
    except KeyboardInterrupt as stop:
        raise KeyboardInterrupt(f"{stop}; run the same command again to resume") from None
    print(f"wrote {out}: {args.episodes} episodes of {env_id}")
    print(
        f"expert over {stats['episodes_played']} episodes: success {stats['success_rate']:.1%}, "
        f"score {stats['mean_score']:.3f}, median length {stats['median_length']:.0f} steps, "
        f"{stats['collect_seconds']:.0f} s"
    )
    if "stage_rates" in stats:
        print("stages: " + ", ".join(f"{k} {v:.1%}" for k, v in stats["stage_rates"].items()))
    last = args.seed_start + stats["episodes_played"] - 1  # failed seeds are played too, and kept out
    print(f"seeds {args.seed_start}-{last} played: a collection to pool with this one (hgar merge) starts at "
          f"--seed-start {last + 1} or later")
    print(f"next: hgar pretrain --task {args.task} --data {out}")
    return 0
